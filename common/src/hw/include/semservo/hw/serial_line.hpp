#pragma once
/// A byte line to a device (RS-232, USB-serial, pseudo-terminal), injectable into drivers so the
/// same driver runs against a real port, a PTY fake or a scripted stub.
#include <chrono>
#include <memory>
#include <string>
#include <string_view>

#include "semservo/core/error.hpp"

namespace semservo::hw {

enum class FlowControl { none, software, hardware };
enum class Parity { none, odd, even };

/// Port settings. Defaults are the NV 40/3's: 19200 8N1 with XON/XOFF.
struct SerialConfig {
  unsigned baud = 19200;
  unsigned data_bits = 8;
  Parity parity = Parity::none;
  unsigned stop_bits = 1;  ///< 1 or 2
  FlowControl flow = FlowControl::software;
};

/// Thread safety: none; a line belongs to one driver.
class SerialLine {
 public:
  virtual ~SerialLine() = default;
  /// Device path or description ("/dev/ttyUSB0", "stub").
  virtual std::string path() const = 0;
  /// Opens and configures the port. Opening an open line is a no-op.
  virtual core::Status open() = 0;
  virtual void close() = 0;
  virtual bool is_open() const = 0;
  /// Writes all bytes or fails: timeout, or unavailable when the peer hung up.
  virtual core::Status write(std::string_view bytes, std::chrono::milliseconds timeout) = 0;
  /// Reads up to and including `delimiter`; returns the bytes without it. Fails with timeout
  /// when no complete line arrives in time (partial bytes are kept for the next read), or
  /// unavailable when the peer hung up.
  virtual core::Result<std::string> read_until(char delimiter,
                                               std::chrono::milliseconds timeout) = 0;
  /// Discards buffered and pending input (stale replies after a timeout).
  virtual void discard_input() = 0;
};

/// A SerialLine over Boost.Asio's serial_port (termios on Linux: raw mode plus `config`).
/// The port is opened by open(), not here.
std::unique_ptr<SerialLine> make_asio_serial_line(std::string path, SerialConfig config = {});

}  // namespace semservo::hw
