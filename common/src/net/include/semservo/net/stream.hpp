#pragma once
/// The byte stream under a Session: a plain TCP socket or TLS over one. Sessions and client
/// connections read and write through this, so the framing, queues and watchdog are written once
/// for both. The plain path is one branch away from the socket's own call.
#include <cstddef>
#include <memory>
#include <tuple>

#include <boost/asio/as_tuple.hpp>
#include <boost/asio/awaitable.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/ssl/stream.hpp>
#include <boost/asio/use_awaitable.hpp>

namespace semservo::net {

/// Thread safety: as the socket's: one read and one write in flight, both on one strand.
class Stream {
 public:
  using tcp = boost::asio::ip::tcp;
  using TlsStream = boost::asio::ssl::stream<tcp::socket>;
  using IoResult = std::tuple<boost::system::error_code, std::size_t>;

  explicit Stream(tcp::socket s) : plain_(std::move(s)) {}
  /// A TLS stream whose handshake has completed.
  explicit Stream(std::unique_ptr<TlsStream> s) : plain_(s->get_executor()), tls_(std::move(s)) {}

  bool is_tls() const noexcept { return tls_ != nullptr; }
  /// The TCP socket (under TLS, its lowest layer): options, endpoints, shutdown, close.
  tcp::socket& socket() noexcept { return tls_ ? tls_->next_layer() : plain_; }
  const tcp::socket& socket() const noexcept { return tls_ ? tls_->next_layer() : plain_; }

  template <class MutableBuffers>
  boost::asio::awaitable<IoResult> async_read_some(const MutableBuffers& b) {
    constexpr auto token = boost::asio::as_tuple(boost::asio::use_awaitable);
    if (tls_) return tls_->async_read_some(b, token);
    return plain_.async_read_some(b, token);
  }
  /// Under TLS only the first non-empty buffer is written per call (one record); callers loop.
  template <class ConstBuffers>
  boost::asio::awaitable<IoResult> async_write_some(const ConstBuffers& b) {
    constexpr auto token = boost::asio::as_tuple(boost::asio::use_awaitable);
    if (tls_) return tls_->async_write_some(b, token);
    return plain_.async_write_some(b, token);
  }

 private:
  tcp::socket plain_;  ///< unused (never opened) under TLS
  std::unique_ptr<TlsStream> tls_;
};

}  // namespace semservo::net
