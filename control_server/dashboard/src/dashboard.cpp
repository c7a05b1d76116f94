#include "semservo/dashboard/dashboard.hpp"

#include <optional>
#include <thread>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/thread_pool.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/auth/permissions.hpp"
#include "semservo/config/daemon_config.hpp"
#include "semservo/dashboard/api.hpp"
#include "semservo/dashboard/http_util.hpp"
#include "semservo/dashboard/live_feed.hpp"
#include "semservo/dashboard/login_store.hpp"
#include "semservo/dashboard/ws_hub.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/server.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::dashboard {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace websocket = beast::websocket;
namespace pb = semservo::v1;
using asio::ip::tcp;
constexpr auto kTuple = asio::as_tuple(asio::use_awaitable);

/// The parts (logins, API, live feed, WebSocket hub) and the network they share: the accept
/// loop and one coroutine per HTTP connection on the network thread, the API on the pool.
struct Dashboard::Impl : std::enable_shared_from_this<Impl> {
  DashboardOptions opts;
  control_server::ImageLink& link;
  tasks::TaskRunner* runner;
  LoginStore logins;
  Api api;
  LiveFeed feed;
  WsHub hub;

  std::unique_ptr<asio::io_context> io = std::make_unique<asio::io_context>();
  std::unique_ptr<asio::thread_pool> pool = std::make_unique<asio::thread_pool>(2);
  std::optional<tcp::acceptor> acceptor;
  std::thread io_thread;
  std::uint16_t port = 0;
  bool started = false, stopped = false;
  int watcher = 0;

  Impl(DashboardOptions o, control_server::ImageLink& l, tasks::TaskRunner* r)
      : opts(std::move(o)),
        link(l),
        runner(r),
        logins(opts),
        api(opts, logins, link, runner),
        feed(link, opts.max_fps, opts.max_image_px, sinks()),
        hub(logins, feed) {}
  Impl(const Impl&) = delete;

  /// The feed's messages go to the hub on the network thread.
  FeedSinks sinks() {
    FeedSinks s;
    s.watched = [this] { return hub.count() > 0; };
    s.status = [this] { return api.status_json(); };
    s.text = [this](TextPtr msg, bool keep_all) {
      asio::post(*io, [this, msg, keep_all] { hub.broadcast_text(msg, keep_all); });
    };
    s.frame = [this](FramePtr f) { asio::post(*io, [this, f] { hub.broadcast_frame(f); }); };
    return s;
  }

  asio::awaitable<void> accept_loop() {
    while (true) {
      auto [ec, sock] = co_await acceptor->async_accept(kTuple);
      if (ec) {
        if (ec == asio::error::operation_aborted || !acceptor->is_open()) co_return;
        continue;
      }
      asio::co_spawn(*io, serve(std::move(sock)), asio::detached);
    }
  }

  /// Answers one request of a peer refused by protected mode with 403 and the reason.
  asio::awaitable<void> refuse_remote(tcp::socket sock) {
    beast::tcp_stream stream(std::move(sock));
    stream.expires_after(std::chrono::seconds(5));
    beast::flat_buffer buf;
    http::request<http::string_body> req;
    auto [ec, n] = co_await http::async_read(stream, buf, req, kTuple);
    if (ec) co_return;
    http::response<http::string_body> res{http::status::forbidden, req.version()};
    res.set(http::field::content_type, "text/plain; charset=utf-8");
    res.body() =
        "refused: this dashboard runs in protected mode (no [auth] credentials configured), so it "
        "serves only "
        "browsers on its own machine (loopback); configure [auth] credentials to allow remote "
        "ones\n";
    res.keep_alive(false);
    res.prepare_payload();
    auto [wec, wn] = co_await http::async_write(stream, res, kTuple);
    (void)wec;
  }

  // The coroutines below capture `this` raw: stop() destroys every suspended one before the
  // Impl goes. No temporary with a destructor appears inside a co_await expression (GCC 12
  // destroys such temporaries twice).
  asio::awaitable<void> serve(tcp::socket sock) {
    beast::error_code pec;
    const auto ep = sock.remote_endpoint(pec);
    const std::string peer = pec ? std::string("?") : ep.address().to_string();
    if (!logins.auth_required() && !opts.insecure_no_auth &&
        (pec || !net::is_loopback(ep.address()))) {
      spdlog::warn(
          "dashboard: protected mode: refusing {}: not a loopback address and no [auth] "
          "credentials",
          peer);
      co_await refuse_remote(std::move(sock));
      co_return;
    }
    beast::tcp_stream stream(std::move(sock));
    beast::flat_buffer buf;
    try {
      while (true) {
        stream.expires_after(std::chrono::seconds(60));
        http::request_parser<http::string_body> parser;
        parser.body_limit(64 * 1024);
        parser.header_limit(16 * 1024);
        auto [ec, n] = co_await http::async_read(stream, buf, parser, kTuple);
        if (ec) break;
        auto req = parser.release();
        if (websocket::is_upgrade(req)) {
          co_await hub.serve(stream, req, peer);
          co_return;
        }
        // Work that may block (devices, the runner, files, JPEG) runs on the pool.
        auto work = [this, &req, &peer]() -> asio::awaitable<Reply> {
          co_return api.handle(req, peer);
        };
        Reply rep = co_await asio::co_spawn(*pool, work, asio::use_awaitable);
        auto res = make_response(std::move(rep), req);
        auto [wec, wn] = co_await http::async_write(stream, res, kTuple);
        if (wec || !res.keep_alive()) break;
      }
    } catch (const std::exception& e) {
      spdlog::warn("dashboard: connection from {}: {}", peer, e.what());
    }
    beast::error_code ec;
    stream.socket().shutdown(tcp::socket::shutdown_send, ec);
  }
};

std::filesystem::path default_web_root() { return SEMSERVO_DASHBOARD_WEB_ROOT; }

core::Result<std::optional<DashboardOptions>> load_dashboard_options(const config::Config& cfg) {
  DashboardOptions o;
  o.web_root = default_web_root();
  if (cfg.dashboard.listen.empty()) return std::optional<DashboardOptions>();
  auto ep = config::endpoint_of(cfg, "dashboard", "listen", cfg.dashboard.listen);
  if (!ep) return ep.error();
  o.listen = *ep;
  if (!cfg.dashboard.web_root.empty()) o.web_root = cfg.dashboard.web_root;
  if (!cfg.auth.credentials.empty()) {
    auto keys = auth::load_key_file(cfg.auth.credentials);
    if (!keys) return keys.error();
    o.keys = std::move(*keys);
    o.limits = auth::rate_limits(cfg.auth);
  }
  return std::optional<DashboardOptions>(std::move(o));
}

Dashboard::Dashboard(DashboardOptions options, control_server::ImageLink& link,
                     tasks::TaskRunner* runner)
    : impl_(std::make_shared<Impl>(std::move(options), link, runner)) {}

Dashboard::~Dashboard() { stop(); }

std::uint16_t Dashboard::port() const { return impl_->port; }

core::Result<std::uint16_t> Dashboard::start() {
  auto& d = *impl_;
  if (d.started) return d.port;
  if (d.opts.web_root.empty() ||
      !std::filesystem::is_regular_file(d.opts.web_root / "index.html")) {
    return core::Error(
        core::Errc::not_found,
        fmt::format("dashboard: no page at '{}' (index.html missing; build the dashboard target "
                    "or set [dashboard] web_root)",
                    d.opts.web_root.string()));
  }
  boost::system::error_code ec;
  auto addr = asio::ip::make_address(d.opts.listen.host, ec);
  if (ec)
    return core::Error(core::Errc::invalid_argument,
                       fmt::format("dashboard: bad address '{}'", d.opts.listen.host));
  if (!d.logins.auth_required() && !d.opts.insecure_no_auth && !net::is_loopback(addr)) {
    return core::Error(
        core::Errc::failed_precondition,
        fmt::format("dashboard: refusing to listen on {} without authentication: every browser "
                    "would be admin. Configure [auth] credentials, listen on 127.0.0.1, or pass "
                    "--insecure-no-auth",
                    d.opts.listen.str()));
  }
  tcp::endpoint ep(addr, d.opts.listen.port);
  d.acceptor.emplace(*d.io);
  d.acceptor->open(ep.protocol(), ec);
  if (!ec) d.acceptor->set_option(asio::socket_base::reuse_address(true), ec);
  if (!ec) d.acceptor->bind(ep, ec);
  if (!ec) d.acceptor->listen(asio::socket_base::max_listen_connections, ec);
  if (ec) {
    return core::Error(core::Errc::unavailable, fmt::format("dashboard: cannot listen on {}: {}",
                                                            d.opts.listen.str(), ec.message()));
  }
  d.port = d.acceptor->local_endpoint().port();
  if (!d.opts.port_file.empty()) {
    if (auto st = net::write_port_file(d.opts.port_file, d.port)) return st;
  }
  if (d.runner) {
    std::weak_ptr<Impl> weak = impl_;
    d.watcher = d.runner->watch([weak](const pb::Envelope& e) {
      if (auto s = weak.lock()) s->feed.on_task_event(e);
    });
  }
  asio::co_spawn(*d.io, d.accept_loop(), asio::detached);
  d.io_thread = std::thread([&d] {
    auto guard = asio::make_work_guard(*d.io);
    d.io->run();
  });
  d.feed.start();
  d.started = true;
  if (!d.logins.auth_required() && d.opts.insecure_no_auth) {
    spdlog::warn(
        "dashboard: --insecure-no-auth: no [auth] credentials; anyone who reaches {} may operate",
        d.opts.listen.host);
  } else if (!d.logins.auth_required()) {
    spdlog::warn(
        "dashboard: protected mode: no [auth] credentials, so only loopback browsers are served "
        "(as admin)");
  }
  spdlog::info("dashboard on http://{}:{}/ (page from {})", d.opts.listen.host, d.port,
               d.opts.web_root.string());
  return d.port;
}

void Dashboard::stop() {
  auto& d = *impl_;
  if (!d.started || d.stopped) return;
  d.stopped = true;
  if (d.runner) d.runner->unwatch(d.watcher);
  d.feed.stop();
  asio::post(*d.io, [&d] {
    boost::system::error_code ec;
    d.acceptor->close(ec);
    d.hub.close_all();
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  d.io->stop();
  if (d.io_thread.joinable()) d.io_thread.join();
  // Requests still queued for the pool are dropped with it; their coroutines resume on the
  // stopped context, so the pool goes before the context. Destroying the context then destroys
  // every coroutine still suspended on it, after the I/O objects that live outside them.
  d.pool->stop();
  d.pool->join();
  d.pool.reset();
  d.hub.clear();
  d.acceptor.reset();
  d.io.reset();
}

}  // namespace semservo::dashboard
