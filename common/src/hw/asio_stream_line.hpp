#pragma once
// The blocking-with-timeout read and write that the Asio SerialLines (serial port, TCP bridge)
// share. Each call runs the private io_context for at most its timeout, so a silent or hung-up
// peer can never block a caller forever. Private to the hw library.
#include <fmt/format.h>
#include <array>
#include <boost/asio/io_context.hpp>
#include <boost/asio/write.hpp>
#include <cerrno>
#include <chrono>
#include <string>

#include "semservo/hw/serial_line.hpp"

namespace semservo::hw::detail {

inline bool is_hang_up(const boost::system::error_code& ec) {
  namespace asio = boost::asio;
  return ec == asio::error::eof || ec.value() == EIO || ec == asio::error::bad_descriptor ||
         ec == asio::error::broken_pipe || ec == asio::error::connection_reset ||
         ec.value() == ENXIO;
}

/// A SerialLine over an Asio stream (serial_port, ip::tcp::socket); the derived class opens it.
template <class Stream>
class AsioStreamLine : public SerialLine {
 public:
  explicit AsioStreamLine(std::string path) : path_(std::move(path)), stream_(io_) {}

  std::string path() const override { return path_; }
  bool is_open() const override { return stream_.is_open(); }

  void close() override {
    boost::system::error_code ignored;
    stream_.close(ignored);
    pending_.clear();
  }

  core::Status write(std::string_view bytes, std::chrono::milliseconds timeout) override {
    if (!stream_.is_open())
      return {core::Errc::failed_precondition, fmt::format("{} is not open", path_)};
    boost::system::error_code result;
    bool done = false;
    boost::asio::async_write(stream_, boost::asio::buffer(bytes.data(), bytes.size()),
                             [&](const boost::system::error_code& ec, std::size_t) {
                               result = ec;
                               done = true;
                             });
    if (!run_until_done(done, timeout))
      return {core::Errc::timeout,
              fmt::format("write to {} did not complete within {} ms", path_, timeout.count())};
    if (result) return io_error("write to", result);
    return {};
  }

  core::Result<std::string> read_until(char delimiter, std::chrono::milliseconds timeout) override {
    if (!stream_.is_open())
      return core::Error{core::Errc::failed_precondition, fmt::format("{} is not open", path_)};
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      if (auto pos = pending_.find(delimiter); pos != std::string::npos) {
        std::string line = pending_.substr(0, pos);
        pending_.erase(0, pos + 1);
        return line;
      }
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline)
        return core::Error{core::Errc::timeout, fmt::format("no complete line from {} within {} ms",
                                                            path_, timeout.count())};
      std::array<char, 512> chunk{};
      boost::system::error_code result;
      std::size_t n = 0;
      bool done = false;
      stream_.async_read_some(boost::asio::buffer(chunk),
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
      if (result && result != boost::asio::error::operation_aborted)
        return io_error("read from", result);
    }
  }

 protected:
  /// Runs the io_context until `done` or the timeout; on timeout cancels and drains.
  bool run_until_done(bool& done, std::chrono::milliseconds timeout) {
    io_.restart();
    io_.run_for(timeout);
    if (done) return true;
    boost::system::error_code ignored;
    stream_.cancel(ignored);
    io_.restart();
    io_.run();  // the cancelled handler runs now
    return false;
  }

  core::Error io_error(const char* what, const boost::system::error_code& ec) const {
    if (is_hang_up(ec))
      return {core::Errc::unavailable,
              fmt::format("{} {} failed: the line hung up ({})", what, path_, ec.message())};
    return {core::Errc::unavailable, fmt::format("{} {} failed: {}", what, path_, ec.message())};
  }

  std::string path_;
  boost::asio::io_context io_;
  Stream stream_;
  std::string pending_;  ///< bytes read past the last delimiter
};

}  // namespace semservo::hw::detail
