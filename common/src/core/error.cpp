#include "semservo/core/error.hpp"

namespace semservo::core {
namespace {
class Category final : public std::error_category {
 public:
  const char* name() const noexcept override { return "semservo"; }
  std::string message(int c) const override {
    switch (static_cast<Errc>(c)) {
      case Errc::ok:
        return "ok";
      case Errc::invalid_argument:
        return "invalid argument";
      case Errc::out_of_range:
        return "out of range";
      case Errc::not_found:
        return "not found";
      case Errc::unauthenticated:
        return "unauthenticated";
      case Errc::permission_denied:
        return "permission denied";
      case Errc::unavailable:
        return "unavailable";
      case Errc::busy:
        return "busy";
      case Errc::failed_precondition:
        return "failed precondition";
      case Errc::timeout:
        return "timed out";
      case Errc::protocol_error:
        return "protocol error";
      case Errc::internal:
        return "internal error";
      case Errc::cancelled:
        return "cancelled";
      case Errc::unimplemented:
        return "not available in this build";
    }
    return "unknown error";
  }
};
}  // namespace

const std::error_category& semservo_category() noexcept {
  static const Category c;
  return c;
}
}  // namespace semservo::core
