// SerialLine over a TCP connection to a serial-to-TCP bridge (the read/write loop:
// asio_stream_line.hpp).
#include "semservo/hw/tcp_serial_line.hpp"

#include <boost/asio/connect.hpp>
#include <boost/asio/ip/tcp.hpp>

#include "asio_stream_line.hpp"

namespace semservo::hw {
namespace {

namespace asio = boost::asio;
using asio::ip::tcp;
using core::Errc;

class TcpSerialLine final : public detail::AsioStreamLine<tcp::socket> {
 public:
  TcpSerialLine(std::string host, unsigned short port, std::chrono::milliseconds connect_timeout)
      : AsioStreamLine(fmt::format("tcp:{}:{}", host, port)),
        host_(std::move(host)),
        port_(port),
        connect_timeout_(connect_timeout) {}

  core::Status open() override {
    if (stream_.is_open()) return {};
    boost::system::error_code ec;
    tcp::resolver resolver(io_);
    auto endpoints = resolver.resolve(host_, std::to_string(port_), ec);
    if (ec) return {Errc::unavailable, fmt::format("cannot resolve {}: {}", path_, ec.message())};
    boost::system::error_code result;
    bool done = false;
    asio::async_connect(stream_, endpoints,
                        [&](const boost::system::error_code& e, const tcp::endpoint&) {
                          result = e;
                          done = true;
                        });
    if (!run_until_done(done, connect_timeout_)) {
      close();
      return {Errc::unavailable, fmt::format("cannot connect to {}: no answer within {} ms", path_,
                                             connect_timeout_.count())};
    }
    if (result) {
      close();
      return {Errc::unavailable, fmt::format("cannot connect to {}: {}", path_, result.message())};
    }
    stream_.set_option(tcp::no_delay(true), ec);  // short command lines go out at once
    pending_.clear();
    return {};
  }

  /// Drops what is buffered and whatever the socket already holds, without waiting.
  void discard_input() override {
    pending_.clear();
    if (!stream_.is_open()) return;
    boost::system::error_code ec;
    std::array<char, 512> chunk{};
    for (std::size_t n = stream_.available(ec); !ec && n > 0; n = stream_.available(ec))
      stream_.read_some(asio::buffer(chunk.data(), std::min(n, chunk.size())), ec);
  }

 private:
  std::string host_;
  unsigned short port_;
  std::chrono::milliseconds connect_timeout_;
};

}  // namespace

std::unique_ptr<SerialLine> make_tcp_serial_line(std::string host, unsigned short port,
                                                 std::chrono::milliseconds connect_timeout) {
  return std::make_unique<TcpSerialLine>(std::move(host), port, connect_timeout);
}

}  // namespace semservo::hw
