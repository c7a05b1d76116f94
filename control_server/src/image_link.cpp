#include "semservo/control_server/image_link.hpp"

#include <future>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/dispatch.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "semservo/net/convert.hpp"

namespace semservo::control_server {
namespace asio = boost::asio;
namespace pb = semservo::v1;
using core::Errc;
using core::Error;
using net::Envelope;
constexpr auto tuple_awaitable = asio::as_tuple(asio::use_awaitable);

ImageLink::ImageLink(asio::any_io_executor ex, ImageLinkOptions opts)
    : ex_(ex), opts_(std::move(opts)), closed_timer_(ex), backoff_timer_(ex) {
  stats_.image_server = opts_.image_server.str();
  stats_.last_error = "not connected yet";
}

ImageLink::~ImageLink() { stop(); }

void ImageLink::start() {
  started_ = true;
  asio::co_spawn(ex_, run(), [](std::exception_ptr e) {
    if (!e) return;
    try {
      std::rethrow_exception(e);
    } catch (const std::exception& ex) {
      spdlog::error("image link stopped: {}", ex.what());
    }
  });
}

void ImageLink::stop() {
  if (stopping_.exchange(true) || !started_) return;
  std::promise<void> done;
  auto fut = done.get_future();
  asio::dispatch(ex_, [this, &done] {
    closed_timer_.cancel();
    backoff_timer_.cancel();
    if (conn_) conn_->close();
    done.set_value();
  });
  // If the network thread is gone already there is nothing left to close.
  fut.wait_for(std::chrono::seconds(2));
  frame_cv_.notify_all();
}

asio::awaitable<void> ImageLink::run() {
  auto backoff = opts_.backoff_initial;
  std::string last_logged;
  while (!stopping_) {
    net::ConnectOptions co;
    co.server = opts_.image_server;
    co.timeout = opts_.connect_timeout;
    co.session = opts_.session;
    co.software = "semservo-control-server 0.1.0";
    co.peer_kind = "control-server";
    co.server_kind = "image server";
    co.authenticate = opts_.authenticate;
    co.tls = opts_.tls;
    co.tls_server_name = opts_.tls_server_name;
    auto r = co_await net::Connection::connect(
        ex_, co, [this](Envelope&& env) { on_frame(std::move(env)); },
        [this](const Error& why) {
          connected_ = false;
          {
            std::lock_guard lk(m_);
            stats_.connected = false;
            stats_.last_error = why.message();
            ++link_losses_;
          }
          frame_cv_.notify_all();  // waiting tasks learn of the loss now, not at their timeout
          if (!stopping_)
            spdlog::warn("lost image server at {}: {}", opts_.image_server.str(), why.message());
          closed_timer_.cancel();
        });
    if (stopping_) {
      if (r) (*r)->close();
      co_return;
    }
    if (!r) {
      {
        std::lock_guard lk(m_);
        stats_.last_error = r.error().message();
      }
      if (r.error().message() != last_logged) {
        spdlog::warn("{}; retrying with backoff up to {} ms", r.error().message(),
                     opts_.backoff_max.count());
        last_logged = r.error().message();
      }
      backoff_timer_.expires_after(backoff);
      co_await backoff_timer_.async_wait(tuple_awaitable);
      backoff = std::min(backoff * 2, opts_.backoff_max);
      continue;
    }
    conn_ = *r;
    conn_->set_frame_handler([this](core::FramePtr f) { on_frame(std::move(f)); });
    Envelope sub;
    sub.mutable_subscribe()->set_queue_depth(opts_.queue_depth);
    auto sr = co_await conn_->async_request(sub, opts_.request_timeout);
    if (!sr || sr->body_case() != Envelope::kStatus || sr->status().code() != pb::OK) {
      const std::string why =
          !sr ? sr.error().message() : fmt::format("subscribe refused: {}", sr->status().reason());
      spdlog::warn("image server at {}: {}", opts_.image_server.str(), why);
      conn_->close();
      conn_.reset();
      backoff_timer_.expires_after(backoff);
      co_await backoff_timer_.async_wait(tuple_awaitable);
      backoff = std::min(backoff * 2, opts_.backoff_max);
      continue;
    }
    backoff = opts_.backoff_initial;
    last_logged.clear();
    {
      std::lock_guard lk(m_);
      if (ever_connected_) ++stats_.reconnects;
      ever_connected_ = true;
      stats_.connected = true;
      stats_.last_error.clear();
    }
    connected_ = true;
    spdlog::info("connected to image server at {} ({})", opts_.image_server.str(),
                 conn_->server_hello().software());
    while (!conn_->closed() && !stopping_) {
      closed_timer_.expires_at(std::chrono::steady_clock::time_point::max());
      co_await closed_timer_.async_wait(tuple_awaitable);
    }
    connected_ = false;
    conn_.reset();
  }
}

void ImageLink::on_frame(Envelope&& env) {
  if (env.body_case() != Envelope::kFrame) return;  // nothing else is pushed to us today
  auto f = net::frame_from_proto(env.frame());
  if (!f) {
    spdlog::warn("image server sent a bad frame: {}", f.error().message());
    return;
  }
  on_frame(std::move(f).value());
}

void ImageLink::on_frame(core::FramePtr frame) {
  const core::FramePtr* f = &frame;
  std::vector<FrameListener> ls;
  {
    std::lock_guard lk(m_);
    if (latest_ && (*f)->header.sequence > latest_->header.sequence + 1)
      stats_.sequence_gaps += (*f)->header.sequence - latest_->header.sequence - 1;
    latest_ = *f;
    ++stats_.frames_received;
    for (auto& [id, l] : listeners_) ls.push_back(l);
  }
  rate_.tick();
  frame_cv_.notify_all();
  for (auto& l : ls) l(*f);
}

int ImageLink::add_frame_listener(FrameListener l) {
  std::lock_guard lk(m_);
  const int id = next_listener_++;
  listeners_[id] = std::move(l);
  return id;
}

void ImageLink::remove_frame_listener(int id) {
  std::lock_guard lk(m_);
  listeners_.erase(id);
}

core::FramePtr ImageLink::latest() const {
  std::lock_guard lk(m_);
  return latest_;
}

ImageLink::Stats ImageLink::stats() const {
  Stats s;
  {
    std::lock_guard lk(m_);
    s = stats_;
  }
  s.frame_rate_hz = rate_.rate_hz();
  return s;
}

core::Result<core::FramePtr> ImageLink::wait_for_frame(std::uint64_t after_sequence,
                                                       std::uint64_t min_generation,
                                                       std::chrono::milliseconds timeout,
                                                       std::stop_token stop) {
  std::unique_lock lk(m_);
  const std::uint64_t losses_at_start = link_losses_;
  auto fresh = [&] {
    return latest_ && latest_->header.sequence > after_sequence &&
           latest_->header.settings_generation >= min_generation;
  };
  const bool ok = frame_cv_.wait_for(
      lk, stop, timeout, [&] { return stopping_ || fresh() || link_losses_ != losses_at_start; });
  if (stopping_) return Error{Errc::cancelled, "image link stopped"};
  if (!ok && stop.stop_requested())
    return Error{Errc::cancelled, "cancelled while waiting for a frame"};
  if (!fresh() && link_losses_ != losses_at_start)
    return Error{Errc::unavailable,
                 fmt::format("lost the image server at {} while waiting for a frame ({})",
                             opts_.image_server.str(), stats_.last_error)};
  if (!ok)
    return Error{
        Errc::timeout,
        fmt::format("no frame after #{} with settings generation >= {} within {} ms{}",
                    after_sequence, min_generation, timeout.count(),
                    connected_ ? "" : " (image server not connected: " + stats_.last_error + ")")};
  return latest_;
}

core::Error ImageLink::not_connected() const {
  std::lock_guard lk(m_);
  return Error{Errc::unavailable, fmt::format("image server at {} is not connected ({})",
                                              opts_.image_server.str(), stats_.last_error)};
}

void ImageLink::async_request(Envelope env, std::function<void(core::Result<Envelope>)> done) {
  async_request(std::move(env), opts_.request_timeout, std::move(done));
}

void ImageLink::async_request(Envelope env, std::chrono::milliseconds timeout,
                              std::function<void(core::Result<Envelope>)> done) {
  asio::dispatch(ex_, [this, env = std::move(env), timeout, done = std::move(done)]() mutable {
    if (!conn_ || conn_->closed()) {
      done(not_connected());
      return;
    }
    conn_->request(std::move(env), timeout, [done = std::move(done)](core::Result<Envelope> r) {
      if (r && r->body_case() == Envelope::kStatus && r->status().code() != pb::OK) {
        done(net::from_proto(r->status()));
        return;
      }
      done(std::move(r));
    });
  });
}

core::Result<Envelope> ImageLink::request(Envelope env) {
  auto p = std::make_shared<std::promise<core::Result<Envelope>>>();
  auto fut = p->get_future();
  async_request(std::move(env), [p](core::Result<Envelope> r) { p->set_value(std::move(r)); });
  if (fut.wait_for(opts_.request_timeout + std::chrono::seconds(1)) != std::future_status::ready)
    return Error{Errc::timeout, "image server request did not complete (network thread blocked?)"};
  return fut.get();
}

core::Result<v1::SetParamReply> ImageLink::set_param(const std::string& name, double value) {
  Envelope env;
  env.mutable_set_param()->set_name(name);
  env.mutable_set_param()->mutable_value()->set_number(value);
  auto r = request(std::move(env));
  if (!r) return r.error();
  if (r->body_case() != Envelope::kSetParamReply)
    return Error{Errc::protocol_error,
                 fmt::format("image server answered set {} with {}", name, net::body_name(*r))};
  return r->set_param_reply();
}

core::Result<v1::GetParamReply> ImageLink::get_param(const std::string& name) {
  Envelope env;
  env.mutable_get_param()->set_name(name);
  auto r = request(std::move(env));
  if (!r) return r.error();
  if (r->body_case() != Envelope::kGetParamReply)
    return Error{Errc::protocol_error,
                 fmt::format("image server answered get {} with {}", name, net::body_name(*r))};
  return r->get_param_reply();
}

core::Result<std::string> ImageLink::truth_json() {
  Envelope env;
  env.mutable_truth_request();
  auto r = request(std::move(env));
  if (!r) return r.error();
  if (r->body_case() != Envelope::kTruthReply)
    return Error{Errc::protocol_error,
                 fmt::format("image server answered truth with {}", net::body_name(*r))};
  return r->truth_reply().json();
}

}  // namespace semservo::control_server
