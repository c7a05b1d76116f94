#include "semservo/net/server.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/dispatch.hpp>
#include <boost/asio/experimental/awaitable_operators.hpp>
#include <boost/asio/ssl/stream.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "semservo/net/convert.hpp"

namespace semservo::net {
namespace asio = boost::asio;
using asio::ip::tcp;
using core::Errc;
using core::Error;

bool is_loopback(const asio::ip::address& a) {
  if (a.is_v4()) return a.to_v4().is_loopback();
  if (!a.is_v6()) return false;
  const auto v6 = a.to_v6();
  if (v6.is_loopback()) return true;
  return v6.is_v4_mapped() && asio::ip::make_address_v4(asio::ip::v4_mapped, v6).is_loopback();
}

const char* auth_mode_note(bool authenticated, bool insecure_no_auth) {
  if (authenticated) return "";
  return insecure_no_auth ? " (NO AUTHENTICATION: --insecure-no-auth, every client is admin)"
                          : " (protected mode: no authentication, loopback clients only)";
}

Server::Server(asio::any_io_executor ex, ServerOptions opts, Service& service)
    : ex_(ex), opts_(std::move(opts)), service_(service), acceptor_(ex) {}

Server::~Server() {
  boost::system::error_code ec;
  acceptor_.close(ec);
  std::lock_guard lk(m_);
  for (auto& [id, s] : all_) s->close(Error{Errc::cancelled, "server destroyed"});
}

core::Result<std::uint16_t> Server::listen() {
  boost::system::error_code ec;
  auto addr = asio::ip::make_address(opts_.listen.host, ec);
  if (ec) {
    // Accept host names too (e.g. "localhost").
    tcp::resolver r(ex_);
    auto res = r.resolve(opts_.listen.host, std::to_string(opts_.listen.port), ec);
    if (ec || res.empty())
      return Error{Errc::invalid_argument,
                   fmt::format("cannot listen on {}: unknown host", opts_.listen.str())};
    addr = res.begin()->endpoint().address();
  }
  if (protected_mode() && !is_loopback(addr)) {
    return Error{
        Errc::failed_precondition,
        fmt::format(
            "refusing to listen on {} without authentication: every client would be admin. "
            "Configure [auth] credentials (docs/protocol.md, \"Setting up keys\"), listen on "
            "127.0.0.1, or pass --insecure-no-auth to accept unauthenticated clients from any "
            "address",
            opts_.listen.str())};
  }
  tcp::endpoint ep(addr, opts_.listen.port);
  acceptor_.open(ep.protocol(), ec);
  if (!ec) acceptor_.set_option(tcp::acceptor::reuse_address(true), ec);
  if (!ec) acceptor_.bind(ep, ec);
  if (!ec) acceptor_.listen(asio::socket_base::max_listen_connections, ec);
  if (ec) {
    acceptor_.close();
    return Error{Errc::unavailable,
                 fmt::format("cannot listen on {}: {}", opts_.listen.str(), ec.message())};
  }
  port_ = acceptor_.local_endpoint().port();
  if (protected_mode()) {
    spdlog::warn(
        "{}: protected mode: no [auth] credentials configured, so only loopback clients are served "
        "(each as admin) and others are refused",
        opts_.peer_kind);
  } else if (!opts_.authenticator) {
    spdlog::warn(
        "{}: --insecure-no-auth: no authentication; every client that reaches {}:{} is admin",
        opts_.peer_kind, opts_.listen.host, port_);
  }
  return port_;
}

void Server::start() {
  asio::co_spawn(ex_, accept_loop(), [](std::exception_ptr e) {
    if (!e) return;
    try {
      std::rethrow_exception(e);
    } catch (const std::exception& ex) {
      spdlog::error("accept loop ended: {}", ex.what());
    }
  });
}

asio::awaitable<void> Server::accept_loop() {
  while (!stopping_) {
    auto [ec, sock] = co_await acceptor_.async_accept(asio::as_tuple(asio::use_awaitable));
    if (stopping_ || ec == asio::error::operation_aborted) co_return;
    if (ec) {
      spdlog::warn("accept on port {} failed: {}", port_, ec.message());
      continue;
    }
    if (opts_.tls) {
      // Handshakes run beside the accept loop: a slow or silent peer holds up no one else.
      asio::co_spawn(ex_, accept_tls(std::move(sock)), [](std::exception_ptr e) {
        if (!e) return;
        try {
          std::rethrow_exception(e);
        } catch (const std::exception& ex) {
          spdlog::warn("TLS accept: {}", ex.what());
        }
      });
      continue;
    }
    admit(std::make_shared<Session>(std::move(sock), opts_.session));
  }
}

asio::awaitable<void> Server::accept_tls(tcp::socket sock) {
  using namespace asio::experimental::awaitable_operators;
  constexpr auto tuple_awaitable = asio::as_tuple(asio::use_awaitable);
  boost::system::error_code ec;
  const auto rep = sock.remote_endpoint(ec);
  const std::string peer = ec ? "?" : fmt::format("{}:{}", rep.address().to_string(), rep.port());
  asio::steady_timer deadline(ex_);
  deadline.expires_after(opts_.handshake_timeout);
  // A TLS client speaks first with a handshake record (0x16); a semservo client without TLS
  // starts with the little-endian length of a small Hello, whose first byte is never 0x16 for
  // a length below 790. Peeking tells them apart so the plain client learns why it is refused.
  unsigned char first = 0;
  auto peek = co_await (sock.async_receive(asio::buffer(&first, 1), asio::socket_base::message_peek,
                                           tuple_awaitable) ||
                        deadline.async_wait(tuple_awaitable));
  if (peek.index() == 1) {
    spdlog::warn("{}: no TLS handshake from {} within {} ms; closing", opts_.peer_kind, peer,
                 opts_.handshake_timeout.count());
    co_return;
  }
  if (auto [pec, n] = std::get<0>(peek); pec || n == 0 || stopping_) co_return;
  if (first != 0x16) {
    spdlog::warn("{}: refusing plain-TCP connection from {}: this server accepts only TLS",
                 opts_.peer_kind, peer);
    refuse(std::make_shared<Session>(std::move(sock), opts_.session),
           "this server accepts only TLS connections; the client connected without TLS (give it "
           "the server's CA "
           "file: --tls-ca, [client] tls_ca_file or [tls] ca_file)",
           "plain TCP on a TLS port");
    co_return;
  }
  auto tls = std::make_unique<Stream::TlsStream>(std::move(sock), *opts_.tls);
  auto hs = co_await (tls->async_handshake(asio::ssl::stream_base::server, tuple_awaitable) ||
                      deadline.async_wait(tuple_awaitable));
  if (hs.index() == 1) {
    spdlog::warn("{}: TLS handshake with {} did not finish within {} ms; closing", opts_.peer_kind,
                 peer, opts_.handshake_timeout.count());
    co_return;
  }
  if (auto [hec] = std::get<0>(hs); hec) {
    spdlog::warn("{}: TLS handshake with {} failed: {}", opts_.peer_kind, peer,
                 tls_error_text(hec));
    co_return;
  }
  if (stopping_) co_return;
  admit(std::make_shared<Session>(Stream(std::move(tls)), opts_.session));
}

void Server::refuse(const SessionPtr& s, const std::string& why, const std::string& log_why) {
  s->start(
      [why, log_why](const SessionPtr& ss, Envelope&& env) {
        // Draining from here on: later messages are not handled.
        ss->send(make_status(v1::FAILED_PRECONDITION, why, env.request_id()));
        ss->shutdown(std::chrono::milliseconds(500), Error{Errc::failed_precondition, log_why});
      },
      nullptr);
  auto t = std::make_shared<asio::steady_timer>(s->strand(), opts_.handshake_timeout);
  t->async_wait([s, t](const boost::system::error_code& e) {
    if (!e) s->close(Error{Errc::timeout, "no hello within the deadline"});
  });
}

void Server::admit(const SessionPtr& s) {
  if (protected_mode() && !is_loopback(s->peer_address())) {
    spdlog::warn(
        "{}: protected mode: refusing {}: not a loopback address and no authentication is "
        "configured",
        opts_.peer_kind, s->peer());
    refuse(s,
           fmt::format("refused: this {} runs in protected mode (no authentication configured), so "
                       "it serves only "
                       "clients on its own machine (loopback); configure [auth] credentials on it "
                       "to allow remote "
                       "clients",
                       opts_.peer_kind),
           "protected mode: not a loopback peer");
    return;
  }
  {
    std::lock_guard lk(m_);
    if (all_.size() >= opts_.max_sessions) {
      spdlog::warn("refusing {}: {} sessions open", s->peer(), all_.size());
      s->start(nullptr, nullptr);
      s->send(
          make_status(v1::UNAVAILABLE, fmt::format("server busy: {} sessions open", all_.size())));
      s->shutdown(std::chrono::milliseconds(500), Error{Errc::busy, "too many sessions"});
      return;
    }
    all_.emplace(s->id(), s);
  }
  spdlog::debug("session {} from {}{}", s->id(), s->peer(), s->is_tls() ? " (TLS)" : "");
  s->start([this](const SessionPtr& ss, Envelope&& env) { on_session_message(ss, std::move(env)); },
           [this](const SessionPtr& ss, const Error& why) { on_session_closed(ss, why); });
  // The handshake must finish in time, or the slot is released.
  auto t = std::make_shared<asio::steady_timer>(s->strand(), opts_.handshake_timeout);
  t->async_wait([s, t](const boost::system::error_code& e) {
    if (!e && s->phase != Session::Phase::serving)
      s->close(Error{Errc::timeout, "no handshake within the deadline"});
  });
}

void Server::on_session_message(const SessionPtr& s, Envelope&& env) {
  switch (s->phase) {
    case Session::Phase::hello: {
      if (env.body_case() != Envelope::kHello) {
        s->send(
            make_status(v1::FAILED_PRECONDITION,
                        fmt::format("expected hello as the first message, got {}", body_name(env)),
                        env.request_id()));
        s->shutdown(std::chrono::milliseconds(500), Error{Errc::protocol_error, "no hello"});
        return;
      }
      const auto& h = env.hello();
      const std::uint32_t peer_max = h.protocol_version();
      const std::uint32_t peer_min = h.min_protocol_version() ? h.min_protocol_version() : peer_max;
      const std::uint32_t v = std::min(peer_max, kProtocolVersion);
      if (v < std::max(peer_min, kMinProtocolVersion)) {
        const auto why =
            fmt::format("protocol version mismatch: peer speaks {}..{}, this server {}..{}",
                        peer_min, peer_max, kMinProtocolVersion, kProtocolVersion);
        s->send(make_status(v1::FAILED_PRECONDITION, why, env.request_id()));
        s->shutdown(std::chrono::milliseconds(500), Error{Errc::protocol_error, why});
        return;
      }
      s->protocol_version = v;
      s->peer_software = h.software();
      Envelope reply;
      reply.set_request_id(env.request_id());
      auto* rh = reply.mutable_hello();
      rh->set_protocol_version(v);
      rh->set_min_protocol_version(kMinProtocolVersion);
      rh->set_software(opts_.software);
      rh->set_peer_kind(opts_.peer_kind);
      if (opts_.authenticator) {
        s->auth_challenge = opts_.authenticator->make_challenge();
        rh->set_auth_challenge(s->auth_challenge);
        s->phase = Session::Phase::auth;
        s->send(reply);
      } else {
        s->send(reply);
        begin_serving(s);
      }
      return;
    }
    case Session::Phase::auth: {
      if (env.body_case() != Envelope::kAuthRequest) {
        s->send(make_status(v1::UNAUTHENTICATED,
                            fmt::format("authentication required before {}", body_name(env)),
                            env.request_id()));
        s->shutdown(std::chrono::milliseconds(500),
                    Error{Errc::unauthenticated, "no auth request"});
        return;
      }
      auto r = opts_.authenticator->verify(s->peer_address().to_string(), s->auth_challenge,
                                           env.auth_request());
      Envelope reply;
      reply.set_request_id(env.request_id());
      if (!r) {
        reply.mutable_auth_reply()->mutable_status()->set_code(v1::UNAUTHENTICATED);
        reply.mutable_auth_reply()->mutable_status()->set_reason(r.error().message());
        s->send(reply);
        s->shutdown(std::chrono::milliseconds(500), r.error());
        return;
      }
      s->role = *r;
      reply.mutable_auth_reply()->mutable_status()->set_code(v1::OK);
      reply.mutable_auth_reply()->set_role(static_cast<v1::Role>(*r));
      s->send(reply);
      begin_serving(s);
      return;
    }
    case Session::Phase::serving:
      if (env.body_case() == Envelope::kHello || env.body_case() == Envelope::kAuthRequest) {
        s->send(make_status(v1::FAILED_PRECONDITION, "handshake already done", env.request_id()));
        return;
      }
      service_.on_message(s, std::move(env));
      return;
  }
}

void Server::begin_serving(const SessionPtr& s) {
  s->phase = Session::Phase::serving;
  if (!opts_.authenticator)
    s->role = v1::ROLE_ADMIN;  // no authentication configured: trusted loopback
  service_.on_ready(s);
}

void Server::on_session_closed(const SessionPtr& s, const Error& why) {
  {
    std::lock_guard lk(m_);
    all_.erase(s->id());
  }
  dropped_closed_ += s->frames_dropped();
  spdlog::debug("session {} ({}) closed: {}", s->id(), s->peer(), why.message());
  if (s->phase == Session::Phase::serving) service_.on_closed(s, why);
}

void Server::stop(std::chrono::milliseconds deadline) {
  stopping_ = true;
  asio::dispatch(ex_, [this] {
    boost::system::error_code ec;
    acceptor_.close(ec);
  });
  std::vector<SessionPtr> ss;
  {
    std::lock_guard lk(m_);
    for (auto& [id, s] : all_) ss.push_back(s);
  }
  for (auto& s : ss) s->shutdown(deadline, Error{Errc::cancelled, "server shutting down"});
}

std::vector<SessionPtr> Server::sessions() const {
  std::lock_guard lk(m_);
  std::vector<SessionPtr> out;
  for (auto& [id, s] : all_) out.push_back(s);
  return out;
}

std::size_t Server::session_count() const {
  std::lock_guard lk(m_);
  return all_.size();
}

void Server::publish_frame(const WirePtr& frame) {
  std::lock_guard lk(m_);
  for (auto& [id, s] : all_) s->publish(frame);
}

std::uint64_t Server::frames_dropped() const {
  std::uint64_t n = dropped_closed_.load();
  std::lock_guard lk(m_);
  for (auto& [id, s] : all_) n += s->frames_dropped();
  return n;
}

}  // namespace semservo::net
