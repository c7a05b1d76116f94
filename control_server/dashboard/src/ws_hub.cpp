#include "semservo/dashboard/ws_hub.hpp"

#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/beast/websocket.hpp>

namespace semservo::dashboard {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace websocket = beast::websocket;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;
constexpr auto kTuple = asio::as_tuple(asio::use_awaitable);

namespace {
constexpr std::size_t kMaxQueuedText = 512;
}  // namespace

struct WsHub::Session {
  Session(beast::tcp_stream&& s, std::string tok)
      : ws(std::move(s)),
        wake(ws.get_executor(), Clock::time_point::max()),
        token(std::move(tok)) {}
  websocket::stream<beast::tcp_stream> ws;
  asio::steady_timer wake;
  std::string token;
  std::deque<TextPtr> text;
  FramePtr frame;
  bool closed = false;
  void notify() { wake.cancel(); }
  void close() {
    closed = true;
    beast::error_code ec;
    ws.next_layer().socket().close(ec);
    notify();
  }
};

// No temporary with a destructor appears inside a co_await expression (GCC 12 destroys such
// temporaries twice).
asio::awaitable<bool> WsHub::admit(beast::tcp_stream& stream, const Request& req,
                                   const std::string& peer, Who& who) {
  std::optional<http::status> st;
  std::string why;
  if (auto o = req[http::field::origin];
      !o.empty() && origin_authority(o) != std::string(req[http::field::host])) {
    spdlog::warn("dashboard: refused WebSocket from {}: cross-origin ({})", peer, std::string(o));
    st = http::status::forbidden, why = "cross-origin WebSocket refused";
  } else if (req.target() != "/ws") {
    st = http::status::not_found, why = "the WebSocket is at /ws";
  } else if (who = logins_.identify(std::string_view(req[http::field::cookie])); !who.ok) {
    spdlog::info("dashboard: WebSocket from {}: not logged in", peer);
    st = http::status::unauthorized, why = "not logged in";
  }
  if (!st) co_return true;
  http::response<http::string_body> res{*st, req.version()};
  res.set(http::field::content_type, "application/json");
  res.body() = json{{"error", why}}.dump();
  res.keep_alive(false);
  res.prepare_payload();
  co_await http::async_write(stream, res, kTuple);
  co_return false;
}

asio::awaitable<void> WsHub::serve(beast::tcp_stream& stream, const Request& req,
                                   const std::string& peer) {
  Who w;
  const bool admitted = co_await admit(stream, req, peer, w);
  if (!admitted) co_return;
  stream.expires_never();
  auto s = std::make_shared<Session>(std::move(stream), w.token);
  s->ws.set_option(websocket::stream_base::timeout::suggested(beast::role_type::server));
  s->ws.read_message_max(4096);
  auto [aec] = co_await s->ws.async_accept(req, kTuple);
  if (aec) co_return;
  sessions_.push_back(s);
  ++count_;
  feed_.wake();
  json hello = {{"type", "hello"},
                {"key_id", w.key_id},
                {"role", std::string(auth::role_name(w.role))},
                {"auth_required", logins_.auth_required()}};
  s->text.push_back(std::make_shared<const std::string>(hello.dump()));
  auto snap = feed_.snapshot();
  for (const auto& h : snap.history) s->text.push_back(h);
  if (snap.frame) s->frame = snap.frame;
  asio::co_spawn(s->ws.get_executor(), writer(s), asio::detached);
  beast::flat_buffer buf;
  while (true) {
    auto [ec, n] = co_await s->ws.async_read(buf, kTuple);
    if (ec) break;
    buf.consume(buf.size());  // the page sends nothing the server needs; control is HTTP
  }
  s->closed = true;
  s->notify();
  std::erase(sessions_, s);
  --count_;
}

asio::awaitable<void> WsHub::writer(std::shared_ptr<Session> s) {
  while (!s->closed) {
    if (!s->text.empty()) {
      auto msg = s->text.front();
      s->text.pop_front();
      s->ws.text(true);
      auto [ec, n] = co_await s->ws.async_write(asio::buffer(*msg), kTuple);
      if (ec) break;
      continue;
    }
    if (s->frame) {
      auto f = std::move(s->frame);
      s->frame.reset();
      s->ws.text(true);
      auto [ec, n] = co_await s->ws.async_write(asio::buffer(f->meta), kTuple);
      if (ec) break;
      s->ws.binary(true);
      auto [ec2, n2] = co_await s->ws.async_write(asio::buffer(f->jpeg), kTuple);
      if (ec2) break;
      continue;
    }
    s->wake.expires_at(Clock::time_point::max());
    co_await s->wake.async_wait(kTuple);
  }
  s->closed = true;
  beast::error_code ec;
  s->ws.next_layer().socket().close(ec);
}

void WsHub::broadcast_text(const TextPtr& msg, bool keep_all) {
  for (auto& s : sessions_) {
    if (!keep_all) {
      // Status snapshots supersede each other: keep only the newest queued.
      std::erase_if(s->text, [](const auto& t) { return t->rfind(R"({"type":"status")", 0) == 0; });
    }
    s->text.push_back(msg);
    while (s->text.size() > kMaxQueuedText) s->text.pop_front();
    s->notify();
  }
  // Sessions whose login expired or was logged out are closed.
  for (auto& s : sessions_) {
    if (!s->closed && !logins_.token_valid(s->token)) s->close();
  }
}

void WsHub::broadcast_frame(const FramePtr& frame) {
  for (auto& s : sessions_) {
    s->frame = frame;
    s->notify();
  }
}

void WsHub::close_all() {
  for (auto& s : sessions_) s->close();
}

}  // namespace semservo::dashboard
