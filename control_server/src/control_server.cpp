#include "semservo/control_server/control_server.hpp"

#include <algorithm>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/steady_timer.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/auth/permissions.hpp"
#include "semservo/config/daemon_config.hpp"
#include "semservo/core/process.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/daemon.hpp"
#include "semservo/net/subscription.hpp"

namespace semservo::control_server {
namespace asio = boost::asio;
namespace pb = semservo::v1;
using core::Error;
using net::Envelope;
using net::make_status;

namespace {
const char* kSoftware = "semservo-control-server 0.1.0";
}

core::Status apply_config(const config::Config& c, ControlServerOptions& o) {
  const auto& t = c.control_server;
  auto listen = config::endpoint_of(c, "control_server", "listen", t.listen);
  if (!listen) return listen.error();
  auto image_server = config::endpoint_of(c, "control_server", "image_server", t.image_server);
  if (!image_server) return image_server.error();
  o.listen = *listen;
  o.link.image_server = *image_server;
  config::apply_session(t, o.session);
  // The link takes the message limit and the timing of client sessions, not their queue.
  o.link.session.max_message_bytes = o.session.max_message_bytes;
  o.link.session.heartbeat_interval = o.session.heartbeat_interval;
  o.link.session.idle_timeout = o.session.idle_timeout;
  using ms = std::chrono::milliseconds;
  o.link.backoff_initial = std::max(ms(t.backoff_initial_ms), ms(1));
  o.link.backoff_max = std::max(ms(t.backoff_max_ms), ms(1));
  o.link.connect_timeout = ms(t.connect_timeout_ms);
  o.link.request_timeout = ms(t.request_timeout_ms);
  o.shutdown_deadline = ms(t.shutdown_deadline_ms);
  o.log_level = t.log_level;
  o.port_file = t.port_file;
  o.config_file = c.source;
  return {};
}

ControlServer::ControlServer(ControlServerOptions opts, TaskServiceFactory make_tasks)
    : opts_(std::move(opts)), make_tasks_(std::move(make_tasks)) {
  link_ = std::make_unique<ImageLink>(io_.get_executor(), opts_.link);
}

ControlServer::~ControlServer() { stop(); }

core::Result<std::uint16_t> ControlServer::start() {
  server_ = std::make_unique<net::Server>(
      io_.get_executor(), net::daemon_server_options(opts_, kSoftware, "control-server"), *this);
  auto port = net::listen_and_write_port(*server_, opts_.port_file);
  if (!port) return port.error();
  port_ = *port;
  if (make_tasks_) tasks_ = make_tasks_(*link_, opts_);
  if (!tasks_) tasks_ = std::make_unique<UnimplementedTaskService>();
  link_->add_frame_listener([this](const core::FramePtr& f) { on_frame(f); });
  server_->start();
  link_->start();
  io_thread_ = std::thread([this] {
    core::name_this_thread("ctlsrv-net");
    auto guard = asio::make_work_guard(io_);
    io_.run();
  });
  started_ = true;
  spdlog::info("control server listening on {}:{}, image server {}", opts_.listen.host, port_,
               opts_.link.image_server.str());
  return port_;
}

void ControlServer::stop() {
  if (!started_ || stopped_) return;
  stopped_ = true;
  spdlog::info("control server stopping");
  if (tasks_) tasks_->stop();
  server_->stop(opts_.shutdown_deadline);
  link_->stop();
  net::wait_sessions_closed(*server_, opts_.shutdown_deadline);
  io_.stop();
  if (io_thread_.joinable()) io_thread_.join();
}

void ControlServer::on_frame(const core::FramePtr& f) {
  // Runs on the network thread (the link's connection handler).
  auto wire = net::encode_frame(f, 0, opts_.session.max_message_bytes);
  if (wire) server_->publish_frame(*wire);
  if (grabs_.empty()) return;
  std::vector<PendingGrab> ready;
  auto keep = std::stable_partition(grabs_.begin(), grabs_.end(), [&](const PendingGrab& g) {
    return !*g.answered && !(g.known && f->header.sequence >= g.min_sequence);
  });
  ready.assign(std::make_move_iterator(keep), std::make_move_iterator(grabs_.end()));
  grabs_.erase(keep, grabs_.end());
  for (auto& g : ready) answer_grab(g, f);
}

void ControlServer::answer_grab(const PendingGrab& g, const core::FramePtr& f) {
  if (*g.answered) return;
  *g.answered = true;
  if (auto s = g.session.lock()) {
    net::send_frame(s, f, g.request_id, opts_.session.max_message_bytes);
  }
}

void ControlServer::on_message(const net::SessionPtr& s, Envelope&& env) {
  const auto id = env.request_id();
  if (auth::refuse_unauthorized(s, env)) return;
  if (net::handle_subscription(s, env, opts_.session.frame_queue_depth)) return;
  switch (env.body_case()) {
    case Envelope::kGrab:
      return handle_grab(s, env);
    case Envelope::kStatusRequest:
      return handle_status(s, env);
    case Envelope::kSetParam:
      // A focus curve or a servo error read from images the task did not set up is wrong.
      if (auto holder = tasks_->imaging_holder()) {
        s->send(make_status(
            pb::BUSY,
            fmt::format(
                "set {} refused: {} holds the imaging parameters until it ends; wait for it "
                "or cancel it (semservo cancel)",
                env.set_param().name(), *holder),
            id));
        return;
      }
      return passthrough(s, std::move(env));
    case Envelope::kGetParam:
    case Envelope::kTruthRequest:
      return passthrough(s, std::move(env));
    case Envelope::kTaskRequest:
    case Envelope::kCancelTask:
    case Envelope::kTaskStatusRequest:
    case Envelope::kDeviceCommand:
      tasks_->handle(env, std::make_shared<ClientChannel>(s));
      return;
    default:
      s->send(make_status(pb::UNIMPLEMENTED,
                          fmt::format("the control server does not handle {}", net::body_name(env)),
                          id));
      return;
  }
}

void ControlServer::passthrough(const net::SessionPtr& s, Envelope&& env) {
  const auto id = env.request_id();
  env.set_request_id(0);
  std::weak_ptr<net::Session> weak = s;
  link_->async_request(std::move(env), [weak, id](core::Result<Envelope> r) {
    auto ss = weak.lock();
    if (!ss) return;
    if (!r) {
      ss->send(make_status(r.error(), id));
      return;
    }
    r->set_request_id(id);
    ss->send(*r);
  });
}

void ControlServer::handle_grab(const net::SessionPtr& s, const Envelope& env) {
  const auto& g = env.grab();
  if (!g.wait_new()) {
    if (auto f = link_->latest()) {
      auto w = net::encode_frame(f, env.request_id(), opts_.session.max_message_bytes);
      if (w)
        s->send(std::move(w).value());
      else
        s->send(make_status(w.error(), env.request_id()));
      return;
    }
  }
  if (!link_->connected() && !link_->latest()) {
    s->send(make_status(pb::UNAVAILABLE,
                        fmt::format("no frame yet: image server at {} is not connected ({})",
                                    opts_.link.image_server.str(), link_->stats().last_error),
                        env.request_id()));
    return;
  }
  PendingGrab pg{s, env.request_id(), std::make_shared<bool>(false), 0, !g.wait_new()};
  grabs_.push_back(pg);
  const auto timeout = std::chrono::milliseconds(g.timeout_ms() ? g.timeout_ms() : 10000);
  if (g.wait_new()) {
    // Only the image server knows which frame's scan starts after this request (and so after
    // every setting acknowledged before it): ask it for that frame's header, then answer with
    // the frame itself from the subscription.
    Envelope ask;
    ask.mutable_grab()->set_wait_new(true);
    ask.mutable_grab()->set_header_only(true);
    ask.mutable_grab()->set_timeout_ms(static_cast<std::uint32_t>(timeout.count()));
    link_->async_request(
        std::move(ask), timeout + std::chrono::milliseconds(500),
        [this, pg](core::Result<Envelope> r) {
          if (*pg.answered) return;
          if (!r || r->body_case() != Envelope::kFrame) {
            *pg.answered = true;
            if (auto ss = pg.session.lock())
              ss->send(make_status(
                  !r ? r.error()
                     : Error{core::Errc::protocol_error,
                             fmt::format("image server answered grab with {}", net::body_name(*r))},
                  pg.request_id));
            return;
          }
          const std::uint64_t seq = r->frame().header().sequence();
          if (auto f = link_->latest(); f && f->header.sequence >= seq) {
            answer_grab(pg, f);
            return;
          }
          for (auto& p : grabs_)
            if (p.answered == pg.answered) p.min_sequence = seq, p.known = true;
        });
  }
  // For wait_new the image server's own deadline (with its reason) comes first.
  auto t = std::make_shared<asio::steady_timer>(
      io_, timeout + std::chrono::milliseconds(g.wait_new() ? 250 : 0));
  t->async_wait([t, pg, timeout, this](const boost::system::error_code& ec) {
    if (ec || *pg.answered) return;
    *pg.answered = true;
    if (auto ss = pg.session.lock()) {
      ss->send(make_status(pb::DEADLINE_EXCEEDED,
                           fmt::format("no new frame within {} ms{}", timeout.count(),
                                       link_->connected() ? "" : " (image server not connected)"),
                           pg.request_id));
    }
  });
}

void ControlServer::handle_status(const net::SessionPtr& s, const Envelope& env) {
  Envelope reply;
  reply.set_request_id(env.request_id());
  auto* st = reply.mutable_server_status();
  const auto ls = link_->stats();
  st->set_software(kSoftware);
  st->set_image_server_connected(ls.connected);
  st->set_image_server(ls.image_server);
  st->set_frames_received(ls.frames_received);
  st->set_frame_rate_hz(ls.frame_rate_hz);
  st->set_frames_dropped(server_->frames_dropped());
  st->set_reconnects(ls.reconnects);
  if (auto f = link_->latest()) {
    st->set_last_sequence(f->header.sequence);
    net::to_proto(f->header, *st->mutable_last_header());
  }
  for (const auto& t : tasks_->snapshot()) *st->add_tasks() = t;
  s->send(reply);
}

}  // namespace semservo::control_server
