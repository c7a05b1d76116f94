#pragma once
/// Client side of a link: connect with a timeout, run the hello handshake, then correlate
/// requests with replies by request_id. Messages that answer no pending request (frames,
/// heartbeats, task progress) go to the unsolicited handler.
#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <unordered_map>

#include <boost/asio/awaitable.hpp>
#include <boost/asio/steady_timer.hpp>

#include "semservo/core/error.hpp"
#include "semservo/net/endpoint.hpp"
#include "semservo/net/session.hpp"
#include "semservo/net/tls.hpp"

namespace semservo::net {

struct ConnectOptions {
  Endpoint server{"127.0.0.1", 7002};
  std::chrono::milliseconds timeout{3000};  ///< for TCP connect and for the hello reply each
  SessionOptions session;
  std::string software = "semservo";
  std::string peer_kind = "client";
  /// What the far end is, for error messages ("control server", "image server").
  std::string server_kind = "server";
  /// Answers the server's auth challenge with a key id and HMAC proof (semservo::auth builds
  /// it); empty when this side holds no key.
  std::function<core::Result<v1::AuthRequest>(const std::string& challenge)> authenticate;
  /// Non-null: TLS (make_client_tls_context), the server's certificate verified against its CA
  /// file and against `tls_server_name` (empty: server.host; an IP address is matched to the
  /// certificate's IP entries). Null: plain TCP.
  TlsContextPtr tls;
  std::string tls_server_name;
};

/// Thread safety: request() and close() may be called from any thread; callbacks run on the
/// connection's strand and must not block. connect() and async_request() assume the
/// io_context runs on one thread (as in every semservo process).
class Connection : public std::enable_shared_from_this<Connection> {
 public:
  using Ptr = std::shared_ptr<Connection>;
  using ReplyHandler = std::function<void(core::Result<Envelope>)>;
  using MessageHandler = std::function<void(Envelope&&)>;
  using CloseHandler = std::function<void(const core::Error&)>;

  /// Connects and says hello. Errors read like "cannot reach control server at
  /// 127.0.0.1:7002: connection refused".
  static boost::asio::awaitable<core::Result<Ptr>> connect(boost::asio::any_io_executor ex,
                                                           ConnectOptions opts,
                                                           MessageHandler on_unsolicited,
                                                           CloseHandler on_close);

  /// Sends `env` with a fresh request_id; `on_reply` gets the reply, or timeout/unavailable.
  void request(Envelope env, std::chrono::milliseconds timeout, ReplyHandler on_reply);
  /// A request answered by a frame (grab): `on_frame` gets the frame however it came (one
  /// message, or line blocks reassembled), or the error a Status reply carries.
  using FrameReplyHandler = std::function<void(core::Result<core::FramePtr>)>;
  void request_frame(Envelope env, std::chrono::milliseconds timeout, FrameReplyHandler on_frame);
  /// Coroutine form of request(); must be awaited on this connection's strand.
  boost::asio::awaitable<core::Result<Envelope>> async_request(Envelope env,
                                                               std::chrono::milliseconds timeout);
  /// Streamed frames go to `h` (decoded with one pixel copy, or reassembled from line blocks)
  /// instead of the unsolicited handler.
  void set_frame_handler(std::function<void(core::FramePtr)> h);
  /// Sends without expecting a reply.
  void send(const Envelope& env) { session_->send(env); }
  void close() { session_->close(core::Error{core::Errc::cancelled, "closed by client"}); }

  const v1::Hello& server_hello() const { return server_hello_; }
  /// Role the server granted (ROLE_UNSPECIFIED when it asked for no authentication).
  v1::Role role() const { return role_; }
  const ConnectOptions& options() const { return opts_; }
  Session& session() { return *session_; }
  bool closed() const { return session_->closed(); }

  struct Pending {
    ReplyHandler handler;
    std::shared_ptr<boost::asio::steady_timer> timer;
    FrameReplyHandler frame_handler;  ///< set for request_frame()
  };

  Connection(SessionPtr s, ConnectOptions opts) : session_(std::move(s)), opts_(std::move(opts)) {}
  /// Releasing the last handle closes the link: the session refers back to its connection only
  /// weakly (a strong reference both ways kept every unclosed pair alive for good). Requests
  /// still pending are answered "unavailable" on the strand; the close handler is not called.
  ~Connection();

 private:
  void on_message(Envelope&& env);
  void on_frame(std::uint64_t request_id, core::FramePtr f);
  void send_request(Envelope env, std::chrono::milliseconds timeout, Pending p);
  void on_closed(const core::Error& why);

  SessionPtr session_;
  ConnectOptions opts_;
  v1::Hello server_hello_;
  v1::Role role_ = v1::ROLE_UNSPECIFIED;
  MessageHandler on_unsolicited_;
  std::function<void(core::FramePtr)> frame_handler_;  ///< strand only
  CloseHandler on_close_;
  std::uint64_t next_id_ = 1;
  std::unordered_map<std::uint64_t, Pending> pending_;  ///< strand only
};

using ConnectionPtr = Connection::Ptr;

}  // namespace semservo::net
