#pragma once
/// One framed connection: a reader and a writer coroutine on the session's strand, a heartbeat
/// and idle watchdog, two outgoing lanes (control messages, and a bounded frame queue that drops
/// the oldest frame and counts the drops), and graceful or immediate close.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <string>

#include <boost/asio/awaitable.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>

#include "semservo/core/error.hpp"
#include "semservo/net/framing.hpp"
#include "semservo/net/stream.hpp"

namespace semservo::net {

struct SessionOptions {
  std::size_t max_message_bytes = kDefaultMaxMessageBytes;
  /// A Heartbeat is sent when nothing else was sent for this long.
  std::chrono::milliseconds heartbeat_interval{1000};
  /// Close when nothing at all was received for this long (peer dead or wedged). 0 disables.
  std::chrono::milliseconds idle_timeout{10000};
  /// Close when a write has made no progress (no byte accepted) for this long: the peer stopped
  /// reading. A slow peer that keeps taking a large frame is not closed.
  std::chrono::milliseconds write_timeout{10000};
  /// Non-frame messages waiting to be written; beyond this the peer is not reading: close.
  std::size_t max_control_queue = 4096;
  /// Frames waiting per session; the oldest is dropped beyond this.
  std::size_t frame_queue_depth = 4;
  /// Bytes of frames waiting per session, in its queue and in the publish hand-off each (the
  /// newest is always kept): with frames of 512 MiB a queue of 4 would hold 2 GiB per subscriber.
  std::size_t max_queued_frame_bytes = std::size_t{1} << 30;
  /// Largest frame this side reassembles from line blocks (frame.proto, FrameStart).
  std::size_t max_frame_bytes = kDefaultMaxFrameBytes;
  /// Kernel socket buffer sizes (SO_SNDBUF / SO_RCVBUF); 0 keeps the kernel's auto-tuning.
  /// Frames sitting in kernel buffers are beyond the drop-oldest queue, so a consumer that
  /// wants the newest frame rather than throughput bounds these.
  std::size_t socket_send_buffer_bytes = 0;
  std::size_t socket_receive_buffer_bytes = 0;
};

/// Per-session frame subscription (set by the service, read by publishers).
struct Subscription {
  bool active = false;
  std::uint32_t decimate = 1;         ///< deliver every Nth frame
  std::uint64_t offered = 0;          ///< frames offered since subscribing (for decimation)
  std::uint64_t max_frame_bytes = 0;  ///< frames encoded larger are not sent; 0 = all
};

/// Thread safety: send*, close, shutdown and the counters may be called from any thread; the
/// message and close handlers run on the session's strand and must not block.
class Session : public std::enable_shared_from_this<Session> {
 public:
  using tcp = boost::asio::ip::tcp;
  using Ptr = std::shared_ptr<Session>;
  using MessageHandler = std::function<void(const Ptr&, Envelope&&)>;
  using CloseHandler = std::function<void(const Ptr&, const core::Error&)>;
  using Strand = boost::asio::strand<boost::asio::any_io_executor>;

  Session(tcp::socket socket, SessionOptions opts);
  /// Over TLS (or plain): `stream` has finished any handshake.
  Session(Stream stream, SessionOptions opts);
  ~Session();

  /// Starts reading, writing and heartbeats. Handlers are called on the strand.
  void start(MessageHandler on_message, CloseHandler on_close);
  /// Replaces the message handler (e.g. after a handshake). Call on the strand.
  void set_message_handler(MessageHandler h) { on_message_ = std::move(h); }
  /// Optional: streamed frames (request_id 0) are decoded with one pixel copy and handed here
  /// instead of to the message handler, and so are frames sent in line blocks (FrameStart,
  /// FrameLines), reassembled, with the request_id they answer (0 when streamed). Without a
  /// frame handler, block messages reach the message handler as they are. Call on the strand.
  using FrameHandler = std::function<void(const Ptr&, std::uint64_t request_id, core::FramePtr)>;
  void set_frame_handler(FrameHandler h) { on_frame_ = std::move(h); }

  /// Queues a message on the control lane.
  void send(const Envelope& env);
  void send(WirePtr msg);
  /// Closes now; pending writes are abandoned. The close handler gets `why`.
  void close(core::Error why);
  /// Stops handling input, writes what is queued, then closes; forces the close after `deadline`.
  void shutdown(std::chrono::milliseconds deadline, core::Error why);

  void set_frame_queue_depth(std::size_t n);
  /// A streamed frame for this session if it is serving and subscribed (decimation applied),
  /// from any thread. Frames wait in a hand-off of kMaxPublishedWaiting for the strand, which
  /// keeps the newest and counts the rest as dropped, so a stalled network thread holds a
  /// bounded number of frames instead of one per frame scanned.
  void publish(WirePtr frame);
  static constexpr std::size_t kMaxPublishedWaiting = 16;
  Subscription& subscription() { return subscription_; }  ///< strand only

  const std::string& peer() const { return peer_; }
  /// The peer's address without the port (unspecified when the socket had none).
  const boost::asio::ip::address& peer_address() const { return peer_address_; }
  std::uint64_t id() const { return id_; }
  const SessionOptions& options() const { return opts_; }
  Strand& strand() { return strand_; }
  bool closed() const { return closed_.load(); }
  bool is_tls() const { return stream_.is_tls(); }

  std::uint64_t frames_sent() const { return frames_sent_.load(); }
  std::uint64_t frames_dropped() const { return frames_dropped_.load(); }
  std::uint64_t messages_received() const { return messages_received_.load(); }

  /// Handshake progress and identity, kept by the server (strand only).
  enum class Phase { hello, auth, serving } phase = Phase::hello;
  std::string auth_challenge;  ///< nonce sent in our Hello (empty: no authentication)
  int role = 0;                ///< semservo.v1.Role granted to the peer
  std::uint32_t protocol_version = 0;
  std::string peer_software;

 private:
  boost::asio::awaitable<void> reader();
  boost::asio::awaitable<void> writer();
  boost::asio::awaitable<void> watchdog();
  void enqueue_control(WirePtr msg);
  void enqueue_frame(WirePtr msg);
  void do_close(core::Error why);
  void wake_writer();

  Strand strand_;
  Stream stream_;
  SessionOptions opts_;
  std::string peer_;
  boost::asio::ip::address peer_address_;
  std::uint64_t id_;
  MessageHandler on_message_;
  FrameHandler on_frame_;
  CloseHandler on_close_;
  boost::asio::steady_timer wake_;      ///< the writer sleeps on this until there is work
  boost::asio::steady_timer watchdog_;  ///< heartbeat / idle / write-timeout ticks
  boost::asio::steady_timer drain_deadline_;
  std::deque<WirePtr> control_q_;
  std::deque<WirePtr> frame_q_;
  WirePtr multi_;               ///< a message whose `then` blocks are being written
  std::size_t multi_next_ = 0;  ///< next block of multi_ to write
  bool multi_is_frame_ = false;
  std::size_t frame_depth_;
  Subscription subscription_;
  bool draining_ = false;
  core::Error drain_reason_;
  bool writing_ = false;
  std::chrono::steady_clock::time_point last_rx_, last_tx_, write_started_;
  std::atomic<bool> closed_{false};
  std::atomic<std::uint64_t> frames_sent_{0}, frames_dropped_{0}, messages_received_{0};
  std::mutex published_m_;
  std::deque<WirePtr> published_;  ///< guarded by published_m_
  bool drain_posted_ = false;      ///< guarded by published_m_
  void drain_published();
};

using SessionPtr = Session::Ptr;

}  // namespace semservo::net
