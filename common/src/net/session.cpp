#include "semservo/net/session.hpp"

#include <algorithm>
#include <array>
#include <utility>

#include <fmt/format.h>
#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/ssl/error.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/asio/write.hpp>

#include "semservo/net/convert.hpp"

namespace semservo::net {
namespace asio = boost::asio;
using asio::awaitable;
using asio::use_awaitable;
using core::Errc;
using core::Error;
using Clock = std::chrono::steady_clock;
constexpr auto tuple_awaitable = asio::as_tuple(use_awaitable);

namespace {
std::atomic<std::uint64_t> g_next_id{1};

std::string peer_string(const asio::ip::tcp::socket& s) {
  boost::system::error_code ec;
  auto ep = s.remote_endpoint(ec);
  if (ec) return "?";
  return fmt::format("{}:{}", ep.address().to_string(), ep.port());
}

asio::ip::address peer_address_of(const asio::ip::tcp::socket& s) {
  boost::system::error_code ec;
  auto ep = s.remote_endpoint(ec);
  return ec ? asio::ip::address() : ep.address();
}
}  // namespace

Session::Session(tcp::socket socket, SessionOptions opts)
    : Session(Stream(std::move(socket)), opts) {}

Session::Session(Stream stream, SessionOptions opts)
    : strand_(asio::make_strand(stream.socket().get_executor())),
      stream_(std::move(stream)),
      opts_(opts),
      peer_(peer_string(stream_.socket())),
      peer_address_(peer_address_of(stream_.socket())),
      id_(g_next_id++),
      wake_(strand_, Clock::time_point::max()),
      watchdog_(strand_),
      drain_deadline_(strand_),
      frame_depth_(std::max<std::size_t>(1, opts.frame_queue_depth)) {
  boost::system::error_code ec;
  auto& sock = stream_.socket();
  sock.set_option(tcp::no_delay(true), ec);
  if (opts_.socket_send_buffer_bytes)
    sock.set_option(
        asio::socket_base::send_buffer_size(static_cast<int>(opts_.socket_send_buffer_bytes)), ec);
  if (opts_.socket_receive_buffer_bytes)
    sock.set_option(
        asio::socket_base::receive_buffer_size(static_cast<int>(opts_.socket_receive_buffer_bytes)),
        ec);
  last_rx_ = last_tx_ = Clock::now();
}

Session::~Session() = default;

void Session::start(MessageHandler on_message, CloseHandler on_close) {
  on_message_ = std::move(on_message);
  on_close_ = std::move(on_close);
  auto self = shared_from_this();
  asio::dispatch(strand_, [self] {
    // Each coroutine holds the session alive until it ends; errors end only this session.
    auto log_exc = [self](std::exception_ptr e) {
      if (!e) return;
      try {
        std::rethrow_exception(e);
      } catch (const std::exception& ex) {
        self->do_close(Error{Errc::internal, fmt::format("session error: {}", ex.what())});
      }
    };
    asio::co_spawn(self->strand_, self->reader(), log_exc);
    asio::co_spawn(self->strand_, self->writer(), log_exc);
    asio::co_spawn(self->strand_, self->watchdog(), log_exc);
  });
}

void Session::send(const Envelope& env) {
  auto w = encode(env, opts_.max_message_bytes);
  if (!w) {
    spdlog::error("session {} ({}): not sending {}: {}", id_, peer_, body_name(env),
                  w.error().message());
    return;
  }
  send(std::move(w).value());
}

void Session::send(WirePtr msg) {
  asio::dispatch(strand_, [self = shared_from_this(), m = std::move(msg)]() mutable {
    self->enqueue_control(std::move(m));
  });
}

void Session::publish(WirePtr frame) {
  bool post = false;
  {
    std::lock_guard lk(published_m_);
    published_.push_back(std::move(frame));
    // Bounded in count and in bytes (the newest always stays): large frames waiting for a
    // stalled strand would otherwise hold 16 x 512 MiB.
    std::size_t bytes = 0;
    for (const auto& m : published_) bytes += m->total_size();
    while (published_.size() > kMaxPublishedWaiting ||
           (published_.size() > 1 && bytes > opts_.max_queued_frame_bytes)) {
      bytes -= published_.front()->total_size();
      published_.pop_front();
      ++frames_dropped_;
    }
    post = !std::exchange(drain_posted_, true);
  }
  if (post) asio::post(strand_, [self = shared_from_this()] { self->drain_published(); });
}

void Session::drain_published() {
  std::deque<WirePtr> batch;
  {
    std::lock_guard lk(published_m_);
    batch.swap(published_);
    drain_posted_ = false;
  }
  for (auto& m : batch) {
    if (!subscription_.active || phase != Phase::serving) continue;
    if (subscription_.max_frame_bytes && m->total_size() > subscription_.max_frame_bytes) continue;
    if (subscription_.offered++ % std::max<std::uint32_t>(1, subscription_.decimate) != 0) continue;
    enqueue_frame(std::move(m));
  }
}

void Session::set_frame_queue_depth(std::size_t n) {
  asio::dispatch(strand_, [self = shared_from_this(), n] {
    self->frame_depth_ = std::max<std::size_t>(1, n);
  });
}

void Session::enqueue_control(WirePtr m) {
  if (closed_ || draining_) return;
  if (control_q_.size() >= opts_.max_control_queue) {
    do_close(Error{Errc::unavailable,
                   fmt::format("peer is not reading: {} messages queued", control_q_.size())});
    return;
  }
  control_q_.push_back(std::move(m));
  wake_writer();
}

void Session::enqueue_frame(WirePtr m) {
  if (closed_ || draining_) return;
  std::size_t queued = 0;
  for (const auto& q : frame_q_) queued += q->total_size();
  while (!frame_q_.empty() && (frame_q_.size() >= frame_depth_ ||
                               queued + m->total_size() > opts_.max_queued_frame_bytes)) {
    queued -= frame_q_.front()->total_size();
    frame_q_.pop_front();
    ++frames_dropped_;
  }
  frame_q_.push_back(std::move(m));
  wake_writer();
}

void Session::wake_writer() { wake_.cancel(); }

void Session::close(Error why) {
  asio::dispatch(strand_, [self = shared_from_this(), w = std::move(why)]() mutable {
    self->do_close(std::move(w));
  });
}

void Session::shutdown(std::chrono::milliseconds deadline, Error why) {
  asio::dispatch(strand_, [self = shared_from_this(), deadline, w = std::move(why)]() mutable {
    if (self->closed_ || self->draining_) return;
    self->draining_ = true;
    boost::system::error_code ec;
    self->stream_.socket().shutdown(tcp::socket::shutdown_receive, ec);
    self->drain_deadline_.expires_after(deadline);
    self->drain_deadline_.async_wait([self, w](const boost::system::error_code& e) {
      if (!e) self->do_close(Error{w.code, w.reason + " (write deadline reached)"});
    });
    if (!self->writing_ && self->control_q_.empty() && self->frame_q_.empty() && !self->multi_) {
      self->do_close(std::move(w));
      return;
    }
    // The writer closes once the queues are empty.
    self->drain_reason_ = std::move(w);
    self->wake_writer();
  });
}

void Session::do_close(Error why) {
  if (closed_.exchange(true)) return;
  boost::system::error_code ec;
  stream_.socket().shutdown(tcp::socket::shutdown_both, ec);
  stream_.socket().close(ec);
  wake_.cancel();
  watchdog_.cancel();
  drain_deadline_.cancel();
  control_q_.clear();
  frame_q_.clear();
  multi_.reset();
  if (on_close_) {
    auto h = std::move(on_close_);
    on_close_ = nullptr;
    h(shared_from_this(), why);
  }
  on_message_ = nullptr;
}

awaitable<void> Session::reader() {
  auto self = shared_from_this();
  FrameDecoder dec(opts_.max_message_bytes);
  FrameAssembler assembler(opts_.max_frame_bytes);
  while (!closed_) {
    std::size_t room = 0;
    char* p = dec.prepare(room);
    auto [ec, n] = co_await stream_.async_read_some(asio::buffer(p, room));
    if (closed_) co_return;
    if (ec) {
      if (draining_) co_return;  // we shut our receive side down ourselves
      // A TLS peer that closes without close_notify ends the stream as truncated: a close all the
      // same.
      if (ec == asio::error::eof || ec == asio::ssl::error::stream_truncated) {
        auto st = dec.end_of_stream();
        if (!st) st = assembler.end_of_stream();
        do_close(st ? st : Error{Errc::unavailable, "peer closed the connection"});
      } else {
        do_close(Error{Errc::unavailable, fmt::format("read failed: {}", ec.message())});
      }
      co_return;
    }
    dec.commit(n);
    last_rx_ = Clock::now();
    for (;;) {
      const char* body = nullptr;
      std::size_t len = 0;
      auto r = dec.next_raw(&body, &len);
      core::Result<Envelope> env = Error{};
      if (r && *r) {
        if (on_frame_ && !draining_) {
          auto f = decode_pushed_frame(body, len);
          if (!f)
            r = f.error();
          else if (*f) {
            ++messages_received_;
            on_frame_(self, 0, std::move(**f));
            if (closed_) co_return;
            continue;
          } else if (FrameAssembler::is_part(body, len)) {
            ++messages_received_;
            auto done = assembler.feed(body, len);
            if (!done) {
              r = done.error();
            } else {
              if (*done) on_frame_(self, (*done)->request_id, std::move((*done)->frame));
              if (closed_) co_return;
              continue;
            }
          }
        }
        if (r) {
          env = parse_envelope(body, len);
          if (!env) r = env.error();
        }
      }
      if (!r) {
        spdlog::warn("session {} ({}): {}; closing", id_, peer_, r.error().message());
        // Tell the peer why, then close this connection only.
        auto w = encode(make_status(v1::PROTOCOL_ERROR, r.error().message()));
        if (w) enqueue_control(std::move(w).value());
        shutdown(std::chrono::milliseconds(500), r.error());
        co_return;
      }
      if (!*r) break;
      ++messages_received_;
      if (draining_) continue;
      if (env->body_case() == Envelope::kHeartbeat) continue;  // liveness only
      if (on_message_) on_message_(self, std::move(env).value());
      if (closed_) co_return;
    }
  }
}

awaitable<void> Session::writer() {
  auto self = shared_from_this();
  while (!closed_) {
    if (control_q_.empty() && frame_q_.empty() && !multi_) {
      if (draining_) {
        do_close(drain_reason_);
        co_return;
      }
      wake_.expires_at(Clock::time_point::max());
      co_await wake_.async_wait(tuple_awaitable);
      continue;
    }
    // Control messages go first, also between the blocks of a large frame (a reply or a
    // heartbeat waits for one block, not for 512 MiB); a frame's blocks are never interleaved
    // with another frame's.
    WirePtr m;
    bool is_frame = false, block = false;
    if (!control_q_.empty() && (!multi_ || control_q_.front()->then.empty())) {
      m = std::move(control_q_.front());
      control_q_.pop_front();
    } else if (multi_) {
      m = multi_->then[multi_next_++];
      block = true;
      if (multi_next_ == multi_->then.size()) {
        is_frame = multi_is_frame_;
        multi_.reset();
      }
    } else {
      m = std::move(frame_q_.front());
      frame_q_.pop_front();
      is_frame = true;
    }
    if (!block && !m->then.empty()) {
      // A frame's FrameStart: its blocks follow; the frame counts as sent after the last.
      multi_ = m;
      multi_next_ = 0;
      multi_is_frame_ = is_frame;
      is_frame = false;
    }
    // One gather write per message, as large as the kernel takes (not asio::async_write's 64 KiB
    // pieces). write_started_ is the time of the last progress: the watchdog closes a peer that
    // accepts no bytes for the write timeout, not one that is merely slow to take a big frame.
    const std::size_t head = m->head.size(), total = m->size();
    std::size_t done = 0;
    boost::system::error_code ec;
    writing_ = true;
    write_started_ = Clock::now();
    while (done < total) {
      std::array<asio::const_buffer, 2> bufs;
      if (done < head)
        bufs = {asio::buffer(m->head.data() + done, head - done),
                asio::buffer(m->tail, m->tail_size)};
      else
        bufs = {asio::const_buffer(),
                asio::buffer(m->tail + (done - head), m->tail_size - (done - head))};
      auto [e, n] = co_await stream_.async_write_some(bufs);
      if (closed_) co_return;
      if (e) {
        ec = e;
        break;
      }
      done += n;
      write_started_ = Clock::now();
    }
    writing_ = false;
    if (closed_) co_return;
    if (ec) {
      do_close(Error{Errc::unavailable, fmt::format("write failed: {}", ec.message())});
      co_return;
    }
    last_tx_ = Clock::now();
    if (is_frame) ++frames_sent_;
  }
}

awaitable<void> Session::watchdog() {
  auto self = shared_from_this();
  const auto tick = std::max(std::chrono::milliseconds(20),
                             std::min(opts_.heartbeat_interval, std::chrono::milliseconds(250)));
  while (!closed_) {
    watchdog_.expires_after(tick);
    (void)co_await watchdog_.async_wait(tuple_awaitable);
    if (closed_) co_return;
    const auto now = Clock::now();
    if (writing_ && opts_.write_timeout.count() > 0 && now - write_started_ > opts_.write_timeout) {
      do_close(
          Error{Errc::timeout, fmt::format("{} accepted no bytes for {} ms; peer is not reading",
                                           peer_, opts_.write_timeout.count())});
      co_return;
    }
    if (opts_.idle_timeout.count() > 0 && !draining_ && now - last_rx_ > opts_.idle_timeout) {
      do_close(Error{Errc::timeout, fmt::format("nothing received from {} for {} ms", peer_,
                                                opts_.idle_timeout.count())});
      co_return;
    }
    if (!draining_ && !writing_ && control_q_.empty() && frame_q_.empty() && !multi_ &&
        now - last_tx_ >= opts_.heartbeat_interval) {
      Envelope hb;
      hb.mutable_heartbeat()->set_sent_ns(std::chrono::duration_cast<std::chrono::nanoseconds>(
                                              std::chrono::system_clock::now().time_since_epoch())
                                              .count());
      auto w = encode(hb);
      if (w) enqueue_control(std::move(w).value());
      last_tx_ = now;
    }
  }
}

}  // namespace semservo::net
