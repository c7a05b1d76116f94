#include "semservo/image_server/image_server.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/auth/permissions.hpp"
#include "semservo/core/process.hpp"

#include <algorithm>
#include <bit>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/steady_timer.hpp>

#include "param_info.hpp"
#include "semservo/config/daemon_config.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/daemon.hpp"
#include "semservo/net/subscription.hpp"

namespace semservo::image_server {
namespace asio = boost::asio;
namespace pb = semservo::v1;
using core::Errc;
using core::Error;
using net::Envelope;
using net::make_status;

namespace {
const char* kSoftware = "semservo-image-server 0.1.0";
}

core::Status apply_config(const config::Config& c, ImageServerOptions& o) {
  const auto& t = c.image_server;
  auto listen = config::endpoint_of(c, "image_server", "listen", t.listen);
  if (!listen) return listen.error();
  o.listen = *listen;
  config::apply_session(t, o.session);
  o.backend.kind = t.backend;
  o.backend.real_time = t.real_time;
  o.backend.bit_depth = static_cast<int>(t.bit_depth);
  o.backend.seed = static_cast<std::uint64_t>(t.seed);
  o.backend.config_file = c.source;
  o.backend.external_scan = c.external_scan;
  o.continuous = t.scan_mode == "continuous";
  o.shutdown_deadline = std::chrono::milliseconds(t.shutdown_deadline_ms);
  o.log_level = t.log_level;
  o.port_file = t.port_file;
  o.initial_params = c.scan;
  return {};
}

ImageServer::ImageServer(ImageServerOptions opts, Backend backend)
    : opts_(std::move(opts)), backend_(std::move(backend)) {
  if (!backend_.scan) throw std::invalid_argument("image server: backend has no scan controller");
}

ImageServer::~ImageServer() { stop(); }

core::Result<std::uint16_t> ImageServer::start() {
  for (const auto& [name, value] : opts_.initial_params) {
    if (auto st = backend_.scan->set(name, value))
      return Error{st.code, "initial setting " + st.message()};
  }
  server_ = std::make_unique<net::Server>(
      io_.get_executor(), net::daemon_server_options(opts_, kSoftware, "image-server"), *this);
  auto port = net::listen_and_write_port(*server_, opts_.port_file);
  if (!port) return port.error();
  port_ = *port;
  server_->start();
  io_thread_ = std::thread([this] {
    core::name_this_thread("imgsrv-net");
    auto guard = asio::make_work_guard(io_);
    io_.run();
  });
  if (backend_.on_start) backend_.on_start();
  acq_thread_ = std::thread([this] {
    core::name_this_thread("imgsrv-scan");
    acquisition_loop();
  });
  spdlog::info("image server listening on {}:{} (backend {}, {} scanning)", opts_.listen.host,
               port_, backend_.scan->name(), opts_.continuous ? "continuous" : "single-frame");
  return port_;
}

void ImageServer::stop() {
  if (!server_ || stopping_.exchange(true)) return;
  spdlog::info("image server stopping");
  server_->stop(opts_.shutdown_deadline);
  if (backend_.interrupt) backend_.interrupt();
  cv_.notify_all();
  if (acq_thread_.joinable()) acq_thread_.join();
  net::wait_sessions_closed(*server_, opts_.shutdown_deadline);
  io_.stop();
  if (io_thread_.joinable()) io_thread_.join();
}

std::uint64_t ImageServer::frames_dropped() const {
  return server_ ? server_->frames_dropped() : 0;
}

void ImageServer::acquisition_loop() {
  std::uint64_t failures = 0;
  while (!stopping_) {
    if (!opts_.continuous) {
      std::unique_lock lk(m_);
      cv_.wait(lk, [&] { return stopping_ || single_requests_ > 0; });
      if (stopping_) break;
      single_requests_ = 0;  // one scan serves every grab waiting now
    }
    auto r = backend_.scan->acquire();
    if (stopping_) break;
    if (!r) {
      if (failures++ % 50 == 0) spdlog::error("scan failed: {}", r.error().message());
      std::unique_lock lk(m_);
      last_error_ = r.error().message();
      cv_.wait_for(lk, std::chrono::milliseconds(100), [&] { return stopping_.load(); });
      continue;
    }
    failures = 0;
    core::FramePtr frame = std::move(r).value();
    ++frames_acquired_;
    rate_.tick();
    std::vector<PendingGrab> grabs;
    {
      // A grab waits for the first frame scanned after it arrived: a frame that was already
      // being scanned then carries settings older than those acknowledged before the grab.
      std::lock_guard lk(m_);
      latest_ = frame;
      auto fresh = [&](const PendingGrab& g) {
        return frame->header.sequence >= g.min_sequence &&
               frame->header.settings_generation >= g.min_generation;
      };
      auto keep = std::stable_partition(grabs_.begin(), grabs_.end(), [&](const PendingGrab& g) {
        return !fresh(g) && !g.answered->load();
      });
      grabs.assign(std::make_move_iterator(keep), std::make_move_iterator(grabs_.end()));
      grabs_.erase(keep, grabs_.end());
      if (!opts_.continuous && !grabs_.empty())
        single_requests_ = std::max<std::uint64_t>(single_requests_, 1);
    }
    auto wire = net::encode_frame(frame, 0, opts_.session.max_message_bytes);
    if (!wire) {
      std::lock_guard lk(m_);
      if (last_error_ != wire.error().message())
        spdlog::error("cannot publish: {}", wire.error().message());
      last_error_ = wire.error().message();
    } else {
      server_->publish_frame(*wire);
    }
    if (!connection_dropped_ && backend_.connection_should_drop &&
        backend_.connection_should_drop()) {
      // The fault plan's dropped connection: once the frame count is reached, close every
      // served connection abruptly (queued frames are lost, as on a real link failure). Held
      // until a client is connected, so a plan whose count passes before anyone subscribes
      // still drops the first client instead of nobody.
      auto sessions = server_->sessions();
      if (!sessions.empty()) {
        connection_dropped_ = true;
        spdlog::warn("fault plan: dropping {} client connection(s) after frame {}", sessions.size(),
                     frame->header.sequence);
        for (auto& s : sessions)
          s->close(
              Error{Errc::unavailable, fmt::format("fault plan: connection dropped after frame {}",
                                                   frame->header.sequence)});
      }
    }
    for (auto& g : grabs) answer_grab(g, frame);
  }
}

void ImageServer::answer_grab(const PendingGrab& g, const core::FramePtr& frame) {
  auto s = g.session.lock();
  if (!s || g.answered->exchange(true)) return;
  if (g.header_only) {
    Envelope reply;
    reply.set_request_id(g.request_id);
    net::to_proto(frame->header, *reply.mutable_frame()->mutable_header());
    s->send(reply);
    return;
  }
  net::send_frame(s, frame, g.request_id, opts_.session.max_message_bytes);
}

void ImageServer::on_message(const net::SessionPtr& s, Envelope&& env) {
  const auto id = env.request_id();
  if (auth::refuse_unauthorized(s, env)) return;
  if (net::handle_subscription(s, env, opts_.session.frame_queue_depth)) return;
  switch (env.body_case()) {
    case Envelope::kGetParam:
      return handle_get(s, env);
    case Envelope::kSetParam:
      return handle_set(s, env);
    case Envelope::kGrab:
      return handle_grab(s, env);
    case Envelope::kStatusRequest:
      return handle_status(s, env);
    case Envelope::kTruthRequest:
      return handle_truth(s, env);
    default:
      s->send(make_status(pb::UNIMPLEMENTED,
                          fmt::format("the image server does not handle {}", net::body_name(env)),
                          id));
      return;
  }
}

void ImageServer::handle_truth(const net::SessionPtr& s, const Envelope& env) {
  const auto id = env.request_id();
  const pb::TruthRequest& q = env.truth_request();
  if (!backend_.truth_json) {
    s->send(make_status(pb::FAILED_PRECONDITION, "truth is only available with --backend sim", id));
    return;
  }
  Envelope reply;
  reply.set_request_id(id);
  auto* r = reply.mutable_truth_reply();
  r->set_json(backend_.truth_json({q.drift_at_s().begin(), q.drift_at_s().end()}));
  if (q.height_map()) {
    if (!backend_.true_height_map_um) {
      s->send(make_status(pb::FAILED_PRECONDITION, "this backend has no true height map", id));
      return;
    }
    const cv::Mat h = backend_.true_height_map_um();
    const std::size_t bytes = h.total() * sizeof(float);
    // An oversized reply would be dropped at send time and the client left waiting: refuse it.
    if (bytes + r->json().size() + 1024 > opts_.session.max_message_bytes) {
      s->send(make_status(
          pb::OUT_OF_RANGE,
          fmt::format(
              "the true height map of a {}x{} scan is {} MiB, over the {} MiB message limit; "
              "ask at a smaller width/height",
              h.cols, h.rows, bytes >> 20, opts_.session.max_message_bytes >> 20),
          id));
      return;
    }
    static_assert(std::endian::native == std::endian::little,
                  "height_map_um is sent little-endian");
    r->set_height_map_width(static_cast<std::uint32_t>(h.cols));
    r->set_height_map_height(static_cast<std::uint32_t>(h.rows));
    const cv::Mat c = h.isContinuous() ? h : h.clone();
    r->set_height_map_um(std::string(reinterpret_cast<const char*>(c.data), bytes));
  }
  s->send(reply);
}

void ImageServer::handle_get(const net::SessionPtr& s, const Envelope& env) {
  const std::string& name = env.get_param().name();
  Envelope reply;
  reply.set_request_id(env.request_id());
  auto* r = reply.mutable_get_param_reply();
  if (name == "all" || name.empty()) {
    for (const auto& spec : hw::scan_param_specs()) {
      auto v = backend_.scan->get(spec.name);
      if (v) param_info(spec, *v, *r->add_params());
    }
  } else {
    const hw::ParamSpec* spec = hw::find_param_spec(name);
    auto v = spec ? backend_.scan->get(name) : core::Result<double>(Error{Errc::not_found, ""});
    if (!spec || !v) {
      s->send(make_status(pb::NOT_FOUND,
                          fmt::format("unknown parameter '{}' (semservo get all lists them)", name),
                          env.request_id()));
      return;
    }
    param_info(*spec, *v, *r->add_params());
  }
  r->set_next_sequence(backend_.scan->next_sequence());
  s->send(reply);
}

void ImageServer::handle_set(const net::SessionPtr& s, const Envelope& env) {
  const auto& req = env.set_param();
  const hw::ParamSpec* spec = hw::find_param_spec(req.name());
  if (!spec) {
    s->send(
        make_status(pb::NOT_FOUND,
                    fmt::format("unknown parameter '{}' (semservo get all lists them)", req.name()),
                    env.request_id()));
    return;
  }
  auto v = net::numeric_value(req.value(), req.name());
  if (!v) {
    s->send(make_status(v.error(), env.request_id()));
    return;
  }
  if (auto st = backend_.scan->set(req.name(), *v)) {
    spdlog::info("refused {} = {}: {}", req.name(), *v, st.message());
    s->send(make_status(st, env.request_id()));
    return;
  }
  // Read after the set: the frame being scanned now has already taken its number, so this is
  // the first frame that can carry the new value (conservative if a scan starts in between).
  const std::uint64_t effective = backend_.scan->next_sequence();
  Envelope reply;
  reply.set_request_id(env.request_id());
  auto* r = reply.mutable_set_param_reply();
  auto now = backend_.scan->get(req.name());
  param_info(*spec, now ? *now : *v, *r->mutable_param());
  r->set_effective_from_sequence(effective);
  r->set_settings_generation(backend_.scan->settings_generation());
  spdlog::info("{} = {} {} (from frame {})", req.name(), now ? *now : *v, spec->unit, effective);
  s->send(reply);
}

void ImageServer::handle_grab(const net::SessionPtr& s, const Envelope& env) {
  const auto& g = env.grab();
  const bool wait_new = g.wait_new() || !opts_.continuous;
  if (!wait_new) {
    core::FramePtr f;
    {
      std::lock_guard lk(m_);
      f = latest_;
    }
    if (f) {
      answer_grab(PendingGrab{s, env.request_id(), std::make_shared<std::atomic<bool>>(false), 0, 0,
                              g.header_only()},
                  f);
      return;
    }
  }
  // Generation first, then sequence: a frame numbered min_sequence or later takes its settings
  // after both were read, so it also carries at least this generation.
  PendingGrab pg{s, env.request_id(), std::make_shared<std::atomic<bool>>(false), 0,
                 0, g.header_only()};
  pg.min_generation = backend_.scan->settings_generation();
  pg.min_sequence = backend_.scan->next_sequence();
  std::string hint;
  {
    std::lock_guard lk(m_);
    grabs_.push_back(pg);
    ++single_requests_;
    // A large frame at a long dwell takes longer than the default timeout: say how long.
    if (latest_ && latest_->header.scan_end_ns > latest_->header.scan_start_ns)
      hint = fmt::format(
          " (the last frame took {:.1f} s to scan; a fresh one needs the scan in progress to end, "
          "then a whole scan)",
          (latest_->header.scan_end_ns - latest_->header.scan_start_ns) * 1e-9);
  }
  cv_.notify_all();
  const auto timeout = std::chrono::milliseconds(g.timeout_ms() ? g.timeout_ms() : 10000);
  auto t = std::make_shared<asio::steady_timer>(s->strand(), timeout);
  t->async_wait([t, pg, timeout, hint](const boost::system::error_code& ec) {
    if (ec || pg.answered->exchange(true)) return;
    if (auto ss = pg.session.lock())
      ss->send(make_status(pb::DEADLINE_EXCEEDED,
                           fmt::format("no frame within {} ms{}", timeout.count(), hint),
                           pg.request_id));
  });
}

void ImageServer::handle_status(const net::SessionPtr& s, const Envelope& env) {
  Envelope reply;
  reply.set_request_id(env.request_id());
  auto* st = reply.mutable_server_status();
  st->set_software(kSoftware);
  st->set_frames_received(frames_acquired_.load());
  st->set_frame_rate_hz(rate_.rate_hz());
  st->set_frames_dropped(server_->frames_dropped());
  core::FramePtr f;
  {
    std::lock_guard lk(m_);
    f = latest_;
  }
  if (f) {
    st->set_last_sequence(f->header.sequence);
    net::to_proto(f->header, *st->mutable_last_header());
  }
  s->send(reply);
}

}  // namespace semservo::image_server
