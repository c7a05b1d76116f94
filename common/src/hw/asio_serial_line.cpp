// SerialLine over Boost.Asio's serial_port. Each blocking call runs the private io_context for
// at most its timeout, so a silent or hung-up device can never block a caller forever.
#include <termios.h>

#include <fmt/format.h>
#include <array>
#include <boost/asio/io_context.hpp>
#include <boost/asio/serial_port.hpp>
#include <boost/asio/write.hpp>

#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {
namespace {

namespace asio = boost::asio;
using core::Errc;
using core::Error;

bool is_hang_up(const boost::system::error_code& ec) {
  return ec == asio::error::eof || ec.value() == EIO || ec == asio::error::bad_descriptor ||
         ec == asio::error::broken_pipe || ec == asio::error::connection_reset ||
         ec.value() == ENXIO;
}

class AsioSerialLine final : public SerialLine {
 public:
  AsioSerialLine(std::string path, SerialConfig config)
      : path_(std::move(path)), config_(config), port_(io_) {}

  std::string path() const override { return path_; }
  bool is_open() const override { return port_.is_open(); }

  core::Status open() override {
    if (port_.is_open()) return {};
    boost::system::error_code ec;
    port_.open(path_, ec);
    if (ec) return {Errc::unavailable, fmt::format("cannot open {}: {}", path_, ec.message())};
    using sp = asio::serial_port_base;
    sp::parity::type parity = config_.parity == Parity::odd    ? sp::parity::odd
                              : config_.parity == Parity::even ? sp::parity::even
                                                               : sp::parity::none;
    sp::flow_control::type flow = config_.flow == FlowControl::software ? sp::flow_control::software
                                  : config_.flow == FlowControl::hardware
                                      ? sp::flow_control::hardware
                                      : sp::flow_control::none;
    sp::stop_bits::type stop = config_.stop_bits == 2 ? sp::stop_bits::two : sp::stop_bits::one;
    port_.set_option(sp::baud_rate(config_.baud), ec);
    if (!ec) port_.set_option(sp::character_size(config_.data_bits), ec);
    if (!ec) port_.set_option(sp::parity(parity), ec);
    if (!ec) port_.set_option(sp::stop_bits(stop), ec);
    if (!ec) port_.set_option(sp::flow_control(flow), ec);
    if (ec) {
      boost::system::error_code ignored;
      port_.close(ignored);
      return {Errc::unavailable, fmt::format("cannot configure {}: {}", path_, ec.message())};
    }
    pending_.clear();
    return {};
  }

  void close() override {
    boost::system::error_code ignored;
    port_.close(ignored);
    pending_.clear();
  }

  core::Status write(std::string_view bytes, std::chrono::milliseconds timeout) override {
    if (!port_.is_open()) return {Errc::failed_precondition, fmt::format("{} is not open", path_)};
    boost::system::error_code result;
    bool done = false;
    asio::async_write(port_, asio::buffer(bytes.data(), bytes.size()),
                      [&](const boost::system::error_code& ec, std::size_t) {
                        result = ec;
                        done = true;
                      });
    if (!run_until_done(done, timeout))
      return {Errc::timeout,
              fmt::format("write to {} did not complete within {} ms", path_, timeout.count())};
    if (result) return io_error("write to", result);
    return {};
  }

  core::Result<std::string> read_until(char delimiter, std::chrono::milliseconds timeout) override {
    if (!port_.is_open())
      return Error{Errc::failed_precondition, fmt::format("{} is not open", path_)};
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      if (auto pos = pending_.find(delimiter); pos != std::string::npos) {
        std::string line = pending_.substr(0, pos);
        pending_.erase(0, pos + 1);
        return line;
      }
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline)
        return Error{Errc::timeout,
                     fmt::format("no complete line from {} within {} ms", path_, timeout.count())};
      std::array<char, 512> chunk{};
      boost::system::error_code result;
      std::size_t n = 0;
      bool done = false;
      port_.async_read_some(asio::buffer(chunk),
                            [&](const boost::system::error_code& ec, std::size_t k) {
                              result = ec;
                              n = k;
                              done = true;
                            });
      const bool in_time = run_until_done(
          done, std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now) +
                    std::chrono::milliseconds(1));
      pending_.append(chunk.data(), n);
      if (!in_time) continue;  // the loop reports the timeout with what we have
      if (result && result != asio::error::operation_aborted) {
        auto err = io_error("read from", result);
        return err;
      }
    }
  }

  void discard_input() override {
    pending_.clear();
    if (port_.is_open()) ::tcflush(port_.native_handle(), TCIFLUSH);
  }

 private:
  /// Runs the io_context until `done` or the timeout; on timeout cancels and drains.
  bool run_until_done(bool& done, std::chrono::milliseconds timeout) {
    io_.restart();
    io_.run_for(timeout);
    if (done) return true;
    boost::system::error_code ignored;
    port_.cancel(ignored);
    io_.restart();
    io_.run();  // the cancelled handler runs now
    return false;
  }

  Error io_error(const char* what, const boost::system::error_code& ec) const {
    if (is_hang_up(ec))
      return {Errc::unavailable,
              fmt::format("{} {} failed: the line hung up ({})", what, path_, ec.message())};
    return {Errc::unavailable, fmt::format("{} {} failed: {}", what, path_, ec.message())};
  }

  std::string path_;
  SerialConfig config_;
  asio::io_context io_;
  asio::serial_port port_;
  std::string pending_;
};

}  // namespace

std::unique_ptr<SerialLine> make_asio_serial_line(std::string path, SerialConfig config) {
  return std::make_unique<AsioSerialLine>(std::move(path), config);
}

}  // namespace semservo::hw
