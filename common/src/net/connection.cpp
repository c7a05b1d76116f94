#include "semservo/net/connection.hpp"

#include <optional>

#include <openssl/ssl.h>
#include <openssl/x509_vfy.h>

#include <fmt/format.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/connect.hpp>
#include <boost/asio/dispatch.hpp>
#include <boost/asio/experimental/awaitable_operators.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/ssl/stream.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "semservo/net/convert.hpp"
#include "semservo/net/server.hpp"

namespace semservo::net {
namespace asio = boost::asio;
using asio::awaitable;
using asio::ip::tcp;
using core::Errc;
using core::Error;
using namespace asio::experimental::awaitable_operators;
constexpr auto tuple_awaitable = asio::as_tuple(asio::use_awaitable);

namespace {
std::string unreachable(const ConnectOptions& o, const std::string& why) {
  return fmt::format("cannot reach {} at {}: {}", o.server_kind, o.server.str(), why);
}

/// The client side of the TLS handshake on a connected socket, the server's certificate checked
/// for opts.tls_server_name (else the host of opts.server); the TLS stream in `stream`.
awaitable<Error> start_tls(tcp::socket& sock, const ConnectOptions& opts, asio::steady_timer& timer,
                           std::optional<Stream>& stream) {
  auto tls = std::make_unique<Stream::TlsStream>(std::move(sock), *opts.tls);
  const std::string name = opts.tls_server_name.empty() ? opts.server.host : opts.tls_server_name;
  boost::system::error_code aec;
  (void)asio::ip::make_address(name, aec);
  X509_VERIFY_PARAM* vp = SSL_get0_param(tls->native_handle());
  if (!aec) {
    X509_VERIFY_PARAM_set1_ip_asc(vp, name.c_str());
  } else {
    X509_VERIFY_PARAM_set1_host(vp, name.c_str(), name.size());
    SSL_set_tlsext_host_name(tls->native_handle(), name.c_str());
  }
  timer.expires_after(opts.timeout);
  auto hr = co_await (tls->async_handshake(asio::ssl::stream_base::client, tuple_awaitable) ||
                      timer.async_wait(tuple_awaitable));
  if (hr.index() == 1)
    co_return Error{
        Errc::timeout,
        unreachable(opts,
                    fmt::format("no TLS handshake within {} ms (is the server listening with TLS?)",
                                opts.timeout.count()))};
  if (auto [hec] = std::get<0>(hr); hec) {
    const long v = SSL_get_verify_result(tls->native_handle());
    if (v != X509_V_OK)
      co_return Error{
          Errc::unauthenticated,
          unreachable(opts,
                      fmt::format("TLS: server certificate not trusted: {} (checked against the "
                                  "CA file for the name {})",
                                  X509_verify_cert_error_string(v), name))};
    co_return Error{Errc::unavailable,
                    unreachable(opts, "TLS handshake failed: " + tls_error_text(hec))};
  }
  stream.emplace(std::move(tls));
  co_return Error{};
}
}  // namespace

awaitable<core::Result<ConnectionPtr>> Connection::connect(asio::any_io_executor ex,
                                                           ConnectOptions opts,
                                                           MessageHandler on_unsolicited,
                                                           CloseHandler on_close) {
  tcp::resolver resolver(ex);
  asio::steady_timer timer(ex);
  timer.expires_after(opts.timeout);
  auto rr = co_await (
      resolver.async_resolve(opts.server.host, std::to_string(opts.server.port), tuple_awaitable) ||
      timer.async_wait(tuple_awaitable));
  if (rr.index() == 1) co_return Error{Errc::timeout, unreachable(opts, "name lookup timed out")};
  auto [rec, results] = std::get<0>(rr);
  if (rec) co_return Error{Errc::unavailable, unreachable(opts, rec.message())};

  tcp::socket sock(ex);
  timer.expires_after(opts.timeout);
  auto cr = co_await (asio::async_connect(sock, results, tuple_awaitable) ||
                      timer.async_wait(tuple_awaitable));
  if (cr.index() == 1)
    co_return Error{Errc::timeout,
                    unreachable(opts, fmt::format("no answer within {} ms", opts.timeout.count()))};
  auto [cec, ep] = std::get<0>(cr);
  if (cec) {
    std::string m = cec.message();
    if (!m.empty()) m[0] = static_cast<char>(std::tolower(static_cast<unsigned char>(m[0])));
    co_return Error{Errc::unavailable, unreachable(opts, m)};
  }

  std::optional<Stream> stream;
  if (opts.tls) {
    if (auto e = co_await start_tls(sock, opts, timer, stream); e) co_return e;
  } else {
    stream.emplace(std::move(sock));
  }

  auto session = std::make_shared<Session>(std::move(*stream), opts.session);
  auto conn = std::make_shared<Connection>(session, opts);
  conn->on_unsolicited_ = std::move(on_unsolicited);
  conn->on_close_ = std::move(on_close);
  // The session refers to its connection weakly: whoever holds the Connection keeps the link,
  // and releasing it closes the session (~Connection), so the two never keep each other alive.
  const std::weak_ptr<Connection> weak = conn;
  // Frames (streamed, or reassembled from line blocks) come through on_frame.
  session->set_frame_handler([weak](const SessionPtr&, std::uint64_t request_id, core::FramePtr f) {
    if (auto c = weak.lock()) c->on_frame(request_id, std::move(f));
  });
  session->start(
      [weak](const SessionPtr&, Envelope&& env) {
        if (auto c = weak.lock()) c->on_message(std::move(env));
      },
      [weak](const SessionPtr&, const Error& why) {
        if (auto c = weak.lock()) c->on_closed(why);
      });

  Envelope hello;
  auto* h = hello.mutable_hello();
  h->set_protocol_version(kProtocolVersion);
  h->set_min_protocol_version(kMinProtocolVersion);
  h->set_software(opts.software);
  h->set_peer_kind(opts.peer_kind);
  auto reply = co_await conn->async_request(std::move(hello), opts.timeout);
  if (!reply) {
    conn->close();
    co_return Error{reply.error().code, unreachable(opts, reply.error().message())};
  }
  if (reply->body_case() == Envelope::kStatus) {
    conn->close();
    co_return Error{from_proto(reply->status()).code, unreachable(opts, reply->status().reason())};
  }
  if (reply->body_case() != Envelope::kHello) {
    conn->close();
    co_return Error{Errc::protocol_error,
                    unreachable(opts, fmt::format("answered hello with {}", body_name(*reply)))};
  }
  conn->server_hello_ = reply->hello();
  if (!conn->server_hello_.auth_challenge().empty()) {
    if (!opts.authenticate) {
      conn->close();
      co_return Error{Errc::unauthenticated,
                      unreachable(opts, "the server requires authentication and no key was given")};
    }
    auto req = opts.authenticate(conn->server_hello_.auth_challenge());
    if (!req) {
      conn->close();
      co_return Error{req.error().code, unreachable(opts, req.error().message())};
    }
    Envelope auth;
    *auth.mutable_auth_request() = std::move(*req);
    auto ar = co_await conn->async_request(std::move(auth), opts.timeout);
    const Error refused =
        !ar                                    ? ar.error()
        : ar->body_case() == Envelope::kStatus ? from_proto(ar->status())
        : ar->body_case() != Envelope::kAuthReply
            ? Error{Errc::protocol_error, fmt::format("answered auth with {}", body_name(*ar))}
            : from_proto(ar->auth_reply().status());
    if (refused) {
      conn->close();
      co_return Error{refused.code, unreachable(opts, refused.message())};
    }
    conn->role_ = ar->auth_reply().role();
  }
  co_return conn;
}

Connection::~Connection() {
  // No other reference is left, so nothing on the strand touches pending_ any more; its
  // handlers still run there, as every reply handler does.
  if (!pending_.empty()) {
    asio::post(
        session_->strand(), [pending = std::move(pending_), kind = opts_.server_kind]() mutable {
          for (auto& [id, p] : pending) {
            p.timer->cancel();
            p.handler(Error{Errc::unavailable, fmt::format("connection to {} released", kind)});
          }
        });
  }
  session_->close(Error{Errc::cancelled, "connection released by client"});
}

void Connection::request(Envelope env, std::chrono::milliseconds timeout, ReplyHandler on_reply) {
  send_request(std::move(env), timeout, Pending{std::move(on_reply), nullptr, nullptr});
}

void Connection::request_frame(Envelope env, std::chrono::milliseconds timeout,
                               FrameReplyHandler on_frame) {
  // The Envelope handler sees every reply but a reassembled frame: a single-message frame, a
  // Status, or something else.
  auto h = [on_frame](core::Result<Envelope> r) {
    if (!r) return on_frame(r.error());
    if (r->body_case() == Envelope::kFrame) return on_frame(frame_from_proto(r->frame()));
    if (r->body_case() == Envelope::kStatus && r->status().code() != v1::OK)
      return on_frame(from_proto(r->status()));
    on_frame(Error{Errc::protocol_error,
                   fmt::format("answered with {} where a frame was due", body_name(*r))});
  };
  send_request(std::move(env), timeout, Pending{std::move(h), nullptr, std::move(on_frame)});
}

void Connection::send_request(Envelope env, std::chrono::milliseconds timeout, Pending pending) {
  asio::dispatch(session_->strand(), [self = shared_from_this(), env = std::move(env), timeout,
                                      p = std::move(pending)]() mutable {
    if (self->session_->closed()) {
      asio::post(self->session_->strand(),
                 [h = std::move(p.handler), kind = self->opts_.server_kind]() {
                   h(Error{Errc::unavailable, fmt::format("connection to {} is closed", kind)});
                 });
      return;
    }
    const std::uint64_t id = self->next_id_++;
    env.set_request_id(id);
    auto timer = std::make_shared<asio::steady_timer>(self->session_->strand(), timeout);
    p.timer = timer;
    self->pending_.emplace(id, std::move(p));
    timer->async_wait(
        [weak = std::weak_ptr<Connection>(self), id, timeout](const boost::system::error_code& ec) {
          auto c = weak.lock();
          if (ec || !c) return;
          auto it = c->pending_.find(id);
          if (it == c->pending_.end()) return;
          auto handler = std::move(it->second.handler);
          c->pending_.erase(it);
          handler(Error{Errc::timeout, fmt::format("{} did not answer within {} ms",
                                                   c->opts_.server_kind, timeout.count())});
        });
    self->session_->send(env);
  });
}

awaitable<core::Result<Envelope>> Connection::async_request(Envelope env,
                                                            std::chrono::milliseconds timeout) {
  auto timer = std::make_shared<asio::steady_timer>(session_->strand(),
                                                    std::chrono::steady_clock::time_point::max());
  auto slot = std::make_shared<std::optional<core::Result<Envelope>>>();
  request(std::move(env), timeout, [timer, slot](core::Result<Envelope> r) {
    *slot = std::move(r);
    timer->cancel();
  });
  while (!slot->has_value()) co_await timer->async_wait(tuple_awaitable);
  co_return std::move(**slot);
}

void Connection::set_frame_handler(std::function<void(core::FramePtr)> h) {
  asio::dispatch(session_->strand(), [self = shared_from_this(), h = std::move(h)]() mutable {
    self->frame_handler_ = std::move(h);
  });
}

void Connection::on_frame(std::uint64_t request_id, core::FramePtr f) {
  if (request_id != 0) {
    auto it = pending_.find(request_id);
    if (it != pending_.end()) {
      Pending p = std::move(it->second);
      p.timer->cancel();
      pending_.erase(it);
      if (p.frame_handler) return p.frame_handler(std::move(f));
      Envelope env;  // a plain request() answered by a large frame: the one copy it asked for
      env.set_request_id(request_id);
      frame_to_proto(*f, *env.mutable_frame());
      return p.handler(std::move(env));
    }
  }
  if (frame_handler_) return frame_handler_(std::move(f));
  if (on_unsolicited_) {
    Envelope env;
    env.set_request_id(request_id);
    frame_to_proto(*f, *env.mutable_frame());
    on_unsolicited_(std::move(env));
  }
}

void Connection::on_message(Envelope&& env) {
  if (env.request_id() != 0) {
    auto it = pending_.find(env.request_id());
    if (it != pending_.end()) {
      auto h = std::move(it->second.handler);
      it->second.timer->cancel();
      pending_.erase(it);
      h(std::move(env));
      return;
    }
  }
  if (on_unsolicited_) on_unsolicited_(std::move(env));
}

void Connection::on_closed(const Error& why) {
  auto pending = std::move(pending_);
  pending_.clear();
  for (auto& [id, p] : pending) {
    p.timer->cancel();
    p.handler(Error{Errc::unavailable,
                    fmt::format("connection to {} closed: {}", opts_.server_kind, why.message())});
  }
  if (on_close_) {
    auto h = std::move(on_close_);
    on_close_ = nullptr;
    h(why);
  }
  on_unsolicited_ = nullptr;
}

}  // namespace semservo::net
