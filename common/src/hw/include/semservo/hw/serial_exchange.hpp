#pragma once
/// The request/reply exchange the ASCII serial drivers (NV 40/3, MM3A) share: discard stale
/// input, send the command, read lines until one that is not blank after cleaning arrives or the
/// reply timeout passes, and retry reads a given number of times. Errors are prefixed with the
/// device name ("NV40/3 on /dev/ttyUSB0: no reply to 'rk,0' within 200 ms (3 attempts)").
#include <chrono>
#include <functional>
#include <string>

#include "semservo/core/error.hpp"
#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

struct SerialExchange {
  std::string device;      ///< name used in errors, e.g. "MM3A on /dev/ttyUSB1"
  char terminator = '\r';  ///< reply line terminator
  std::string (*clean)(std::string) = nullptr;  ///< strips whitespace, prompts; null: as received
  std::chrono::milliseconds reply_timeout{200};
};

/// A reply as it can stand in an error message: bytes outside printable ASCII as \xNN.
std::string printable(const std::string& reply);

/// Sends `command` with `send` (which writes it and returns its own, already named, error) and
/// returns the first non-blank cleaned reply line. `attempts` >= 1; a timeout retries, a send
/// failure or hang-up does not. Stale bytes from an earlier exchange are discarded first, so a
/// late reply to an earlier attempt never answers this one.
core::Result<std::string> serial_query(SerialLine& line, const SerialExchange& ex,
                                       const std::string& command,
                                       const std::function<core::Status()>& send, int attempts);

}  // namespace semservo::hw
