#pragma once
/// Which role each request needs: viewer (frames, status), operator (tasks, motion, SEM
/// settings), admin (daemon configuration).
#include <string>

#include "semservo/auth/auth.hpp"
#include "semservo/v1/envelope.pb.h"

namespace semservo::auth {

/// Short name of a request for logs and refusals, e.g. "device_command stage move".
std::string request_kind(const semservo::v1::Envelope& request);

/// The lowest role allowed to send `request`. Role::none for handshake messages.
Role required_role(const semservo::v1::Envelope& request);

/// permission_denied naming the request, the client's role and the role needed; ok otherwise.
core::Status authorize(Role role, const semservo::v1::Envelope& request);

/// Maps a Role to the wire enum and back.
semservo::v1::Role to_proto(Role role);
Role from_proto(semservo::v1::Role role);

}  // namespace semservo::auth
