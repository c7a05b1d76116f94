#include "semservo/auth/permissions.hpp"

#include <fmt/format.h>

namespace semservo::auth {

using semservo::v1::Envelope;

std::string request_kind(const Envelope& e) {
  switch (e.body_case()) {
    case Envelope::kHello:
      return "hello";
    case Envelope::kAuthRequest:
      return "auth_request";
    case Envelope::kAuthReply:
      return "auth_reply";
    case Envelope::kStatus:
      return "status";
    case Envelope::kHeartbeat:
      return "heartbeat";
    case Envelope::kSubscribe:
      return "subscribe";
    case Envelope::kUnsubscribe:
      return "unsubscribe";
    case Envelope::kFrame:
      return "frame";
    case Envelope::kGrab:
      return "grab";
    case Envelope::kGetParam:
      return "get_param";
    case Envelope::kSetParam:
      return fmt::format("set_param {}", e.set_param().name());
    case Envelope::kStatusRequest:
      return "status_request";
    case Envelope::kTaskRequest:
      return fmt::format("task_request {}", e.task_request().task());
    case Envelope::kCancelTask:
      return "cancel_task";
    case Envelope::kTaskStatusRequest:
      return "task_status_request";
    case Envelope::kDeviceCommand:
      return fmt::format("device_command {} {}", e.device_command().device(),
                         e.device_command().action());
    case Envelope::kTruthRequest:
      return "truth_request";
    default:
      break;
  }
  return fmt::format("message #{}", static_cast<int>(e.body_case()));
}

Role required_role(const Envelope& e) {
  switch (e.body_case()) {
    case Envelope::kHello:
    case Envelope::kAuthRequest:
    case Envelope::kHeartbeat:
      return Role::none;
    case Envelope::kSubscribe:
    case Envelope::kUnsubscribe:
    case Envelope::kGrab:
    case Envelope::kGetParam:
    case Envelope::kStatusRequest:
    case Envelope::kTaskStatusRequest:
    case Envelope::kTruthRequest:
      return Role::viewer;
    case Envelope::kDeviceCommand:
      return e.device_command().action() == "read" || e.device_command().action().empty()
                 ? Role::viewer
                 : Role::operator_;
    case Envelope::kSetParam:
    case Envelope::kTaskRequest:
    case Envelope::kCancelTask:
      return Role::operator_;
    default:
      break;
  }
  // Anything else a client might send (replies, frames, unknown kinds) is not a request a
  // client may make: only admin may, so such traffic is refused rather than ignored.
  return Role::admin;
}

core::Status authorize(Role role, const Envelope& e) {
  const Role need = required_role(e);
  if (role >= need) return {};
  if (role == Role::none) {
    return core::Error(core::Errc::unauthenticated,
                       fmt::format("{} refused: not authenticated (needs role {})", request_kind(e),
                                   role_name(need)));
  }
  return core::Error(core::Errc::permission_denied,
                     fmt::format("{} refused: role {} may not do this (needs {})", request_kind(e),
                                 role_name(role), role_name(need)));
}

semservo::v1::Role to_proto(Role role) {
  switch (role) {
    case Role::viewer:
      return semservo::v1::ROLE_VIEWER;
    case Role::operator_:
      return semservo::v1::ROLE_OPERATOR;
    case Role::admin:
      return semservo::v1::ROLE_ADMIN;
    case Role::none:
      break;
  }
  return semservo::v1::ROLE_UNSPECIFIED;
}

Role from_proto(semservo::v1::Role role) {
  switch (role) {
    case semservo::v1::ROLE_VIEWER:
      return Role::viewer;
    case semservo::v1::ROLE_OPERATOR:
      return Role::operator_;
    case semservo::v1::ROLE_ADMIN:
      return Role::admin;
    default:
      break;
  }
  return Role::none;
}

}  // namespace semservo::auth
