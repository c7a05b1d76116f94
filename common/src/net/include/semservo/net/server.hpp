#pragma once
/// A listening server: accepts connections, runs the handshake (hello -> [auth] -> serve) and
/// hands served sessions to a Service. Owns every session so it can stop them all.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include <boost/asio/ip/tcp.hpp>

#include "semservo/core/error.hpp"
#include "semservo/net/endpoint.hpp"
#include "semservo/net/session.hpp"
#include "semservo/net/tls.hpp"

namespace semservo::net {

/// Protocol versions this build speaks.
inline constexpr std::uint32_t kProtocolVersion = 1;
inline constexpr std::uint32_t kMinProtocolVersion = 1;

/// The application behind a server. Called on the session's strand; must not block.
class Service {
 public:
  virtual ~Service() = default;
  /// The handshake finished; the session is serving.
  virtual void on_ready(const SessionPtr& s) {}
  /// A message from a serving session (never Hello, AuthRequest or Heartbeat).
  virtual void on_message(const SessionPtr& s, Envelope&& env) = 0;
  virtual void on_closed(const SessionPtr& s, const core::Error& why) {}
};

/// Optional authentication step between hello and serve (challenge-response).
/// Thread safety: called from session strands concurrently.
class Authenticator {
 public:
  virtual ~Authenticator() = default;
  /// Nonce placed in the server's Hello.auth_challenge.
  virtual std::string make_challenge() = 0;
  /// Checks the answer to `challenge` of a client connected from `peer_address` (the address
  /// alone, no port: failures are counted per address); the granted role, or unauthenticated
  /// with a reason.
  virtual core::Result<int> verify(const std::string& peer_address, const std::string& challenge,
                                   const v1::AuthRequest& req) = 0;
};

/// True for 127.0.0.0/8, ::1 and their IPv4-mapped forms (::ffff:127.x.y.z).
bool is_loopback(const boost::asio::ip::address& address);
/// What a daemon appends to its "listening on" line: "" with authentication, else the mode.
const char* auth_mode_note(bool authenticated, bool insecure_no_auth);

struct ServerOptions {
  Endpoint listen{"127.0.0.1", 0};
  SessionOptions session;
  std::string software = "semservo";
  std::string peer_kind = "server";
  std::shared_ptr<Authenticator> authenticator;  ///< null: no authentication step
  /// Without an authenticator every client is admin, so the server runs in protected mode:
  /// listen() refuses a non-loopback address and a peer that is not on loopback is answered
  /// with the reason and closed. True (the daemons' --insecure-no-auth) lifts both.
  bool insecure_no_auth = false;
  std::size_t max_sessions = 64;
  std::chrono::milliseconds handshake_timeout{5000};
  /// Non-null: accept only TLS (make_server_tls_context); a plain-TCP client is answered with a
  /// status saying so and closed. Null: plain TCP.
  TlsContextPtr tls;
};

/// Thread safety: every member may be called from any thread.
class Server {
 public:
  Server(boost::asio::any_io_executor ex, ServerOptions opts, Service& service);
  ~Server();

  /// Binds and listens; returns the bound port (the actual one when opts.listen.port is 0).
  core::Result<std::uint16_t> listen();
  /// Starts accepting (after listen()).
  void start();
  /// Stops accepting and shuts every session down gracefully within `deadline`.
  void stop(std::chrono::milliseconds deadline);

  /// Sessions that finished their handshake.
  std::vector<SessionPtr> sessions() const;
  std::size_t session_count() const;
  /// Offers a frame to every subscribed session (honouring decimation).
  void publish_frame(const WirePtr& frame);
  /// Frames dropped for slow subscribers since start, over all sessions past and present.
  std::uint64_t frames_dropped() const;
  std::uint16_t port() const { return port_; }
  const ServerOptions& options() const { return opts_; }

 private:
  boost::asio::awaitable<void> accept_loop();
  /// TLS handshake for one accepted connection (or the refusal of a plain one), then admit().
  boost::asio::awaitable<void> accept_tls(boost::asio::ip::tcp::socket sock);
  /// Answers the first message of `s` with `why` (FAILED_PRECONDITION) and closes it.
  void refuse(const SessionPtr& s, const std::string& why, const std::string& log_why);
  /// Registers a connected session, starts it and its handshake deadline (or refuses a peer
  /// that is not on loopback in protected mode).
  void admit(const SessionPtr& s);
  void on_session_message(const SessionPtr& s, Envelope&& env);
  void on_session_closed(const SessionPtr& s, const core::Error& why);
  void begin_serving(const SessionPtr& s);
  bool protected_mode() const { return !opts_.authenticator && !opts_.insecure_no_auth; }

  boost::asio::any_io_executor ex_;
  ServerOptions opts_;
  Service& service_;
  boost::asio::ip::tcp::acceptor acceptor_;
  std::uint16_t port_ = 0;
  mutable std::mutex m_;
  std::unordered_map<std::uint64_t, SessionPtr> all_;  ///< every open session
  std::atomic<std::uint64_t> dropped_closed_{0};
  std::atomic<bool> stopping_{false};
};

}  // namespace semservo::net
