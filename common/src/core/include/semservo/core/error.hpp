#pragma once
/// semservo's error category: device and network code return std::error_code with a message a
/// user can act on; algorithms throw only on violated preconditions.
#include <string>
#include <system_error>
#include <utility>

namespace semservo::core {

enum class Errc {
  ok = 0,
  invalid_argument,
  out_of_range,
  not_found,
  unauthenticated,
  permission_denied,
  unavailable,
  busy,
  failed_precondition,
  timeout,
  protocol_error,
  internal,
  cancelled,
  unimplemented,
};

const std::error_category& semservo_category() noexcept;

inline std::error_code make_error_code(Errc e) noexcept {
  return {static_cast<int>(e), semservo_category()};
}

/// An error code with the human-readable reason that goes with it.
struct Error {
  std::error_code code;
  std::string reason;

  Error() = default;
  Error(Errc e, std::string why) : code(make_error_code(e)), reason(std::move(why)) {}
  Error(std::error_code ec, std::string why) : code(ec), reason(std::move(why)) {}
  explicit operator bool() const noexcept { return static_cast<bool>(code); }
  std::string message() const { return reason.empty() ? code.message() : reason; }
};

/// Minimal expected<T, Error> (std::expected is C++23).
template <class T>
class Result {
 public:
  Result(T value) : ok_(true), value_(std::move(value)) {}       // NOLINT(implicit)
  Result(Error error) : ok_(false), error_(std::move(error)) {}  // NOLINT(implicit)
  bool ok() const noexcept { return ok_; }
  explicit operator bool() const noexcept { return ok_; }
  const T& value() const& { return value_; }
  T& value() & { return value_; }
  T&& value() && { return std::move(value_); }
  const T& operator*() const& { return value_; }
  T& operator*() & { return value_; }
  const T* operator->() const { return &value_; }
  T* operator->() { return &value_; }
  const Error& error() const { return error_; }
  T value_or(T fallback) const& { return ok_ ? value_ : std::move(fallback); }

 private:
  bool ok_;
  T value_{};
  Error error_{};
};

/// Result for operations with no value.
using Status = Error;  ///< empty (falsy) Status means success

}  // namespace semservo::core

template <>
struct std::is_error_code_enum<semservo::core::Errc> : std::true_type {};
