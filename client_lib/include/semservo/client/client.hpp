#pragma once
/// The C++ client API for the control server (and, for tools and tests, the image server):
/// connect, status, grab, get/set SEM parameters, subscribe to frames, truth queries, and a
/// generic request() for later calls (tasks). Calls block; the network runs on the client's
/// own thread.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/core/frame_queue.hpp"
#include "semservo/net/connection.hpp"

namespace semservo::client {

struct ClientOptions {
  std::chrono::milliseconds request_timeout{5000};
  net::SessionOptions session;
  std::string software = "semservo-client 0.1.0";
  std::string server_kind = "control server";  ///< used in error messages
  /// Answers the server's auth challenge (semservo::auth::make_client_authenticate).
  std::function<core::Result<v1::AuthRequest>(const std::string&)> authenticate;
  /// Non-null: TLS (net::make_client_tls_context or auth::load_client_tls); the server's
  /// certificate must name `tls_server_name` (empty: the host connected to).
  net::TlsContextPtr tls;
  std::string tls_server_name;
};

/// Thread safety: every member may be called from any thread, except that frame callbacks and
/// message handlers run on the client's network thread (keep them short: while one runs no
/// other message is read, and the server drops the oldest frames queued for us). Once
/// subscribe(), unsubscribe() or set_message_handler() returns on another thread, the callback
/// or handler it replaced is not running and never runs again, so what it refers to may go.
class Client {
 public:
  using FrameCallback = std::function<void(const core::FramePtr&)>;
  using MessageHandler = std::function<void(const net::Envelope&)>;

  explicit Client(ClientOptions opts = {});
  ~Client();
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  /// Connects and says hello; errors read "cannot reach control server at HOST:PORT: ...".
  core::Status connect(const std::string& host, std::uint16_t port,
                       std::chrono::milliseconds timeout = std::chrono::milliseconds(3000));
  /// Same with "HOST:PORT".
  core::Status connect(const std::string& endpoint,
                       std::chrono::milliseconds timeout = std::chrono::milliseconds(3000));
  void close();
  bool connected() const;
  /// The server's Hello (software, protocol version).
  v1::Hello hello() const;

  core::Result<v1::ServerStatus> status();
  /// The latest frame, or (wait_new) a fresh one: scanned after this call, so every setting
  /// set_param() had acknowledged is in force. A frame the server returns that is older than an
  /// acknowledged setting (sequence < effective_from_sequence or an older settings generation)
  /// is an error (failed_precondition naming both), never handed out as fresh.
  core::Result<core::FramePtr> grab(
      bool wait_new = false, std::chrono::milliseconds timeout = std::chrono::milliseconds(10000));
  core::Result<v1::ParamInfo> get_param(const std::string& name);
  core::Result<std::vector<v1::ParamInfo>> get_all_params();
  core::Result<v1::SetParamReply> set_param(const std::string& name, double value);
  /// Ground truth JSON (simulator backend only).
  core::Result<std::string> truth_json();
  /// The same with the request's extras (true height map, true drift at given frame times).
  core::Result<v1::TruthReply> truth(const v1::TruthRequest& request);

  /// Streams frames into `queue` (which applies its own policy and counts its own drops).
  /// `server_queue_depth` 0 keeps the server default; `decimate` N delivers every Nth frame;
  /// `max_frame_bytes` > 0 skips frames larger than that (a live view that wants small frames
  /// only), so none of a large frame's bytes travel to this client. Frames over the message
  /// limit arrive in line blocks and are reassembled, one at a time
  /// (SessionOptions::max_frame_bytes).
  core::Status subscribe(std::shared_ptr<core::FrameQueue> queue,
                         std::uint32_t server_queue_depth = 0, std::uint32_t decimate = 1,
                         std::uint64_t max_frame_bytes = 0);
  /// Streams frames to `callback` on the network thread.
  core::Status subscribe(FrameCallback callback, std::uint32_t server_queue_depth = 0,
                         std::uint32_t decimate = 1, std::uint64_t max_frame_bytes = 0);
  core::Status unsubscribe();

  /// Any request; the reply envelope as received (a Status reply is returned, not an error).
  core::Result<net::Envelope> request(net::Envelope env, std::chrono::milliseconds timeout);
  core::Result<net::Envelope> request(net::Envelope env) {
    return request(std::move(env), opts_.request_timeout);
  }
  /// Messages the server pushes that answer no request and are not frames (task progress...).
  void set_message_handler(MessageHandler h);

  std::uint64_t frames_received() const { return frames_received_.load(); }
  /// Frames the server scanned between two we received (dropped upstream or decimated).
  std::uint64_t sequence_gaps() const { return sequence_gaps_.load(); }

 private:
  void on_unsolicited(net::Envelope&& env);
  void on_frame(core::FramePtr f);
  /// Returns once no frame callback or message handler is running (at once on the network
  /// thread, where the caller is that callback).
  void wait_for_callbacks();
  core::Status do_subscribe(std::uint32_t depth, std::uint32_t decimate,
                            std::uint64_t max_frame_bytes);
  core::Result<net::Envelope> call(net::Envelope env, std::chrono::milliseconds timeout,
                                   net::Envelope::BodyCase want);

  ClientOptions opts_;
  struct Io;
  std::unique_ptr<Io> io_;
  std::thread::id io_thread_;  ///< the network thread
  mutable std::mutex m_;
  net::ConnectionPtr conn_;
  std::shared_ptr<core::FrameQueue> queue_;
  FrameCallback callback_;
  MessageHandler handler_;
  std::mutex callback_m_;  ///< held by the network thread while a callback or handler runs
  std::atomic<std::uint64_t> frames_received_{0}, sequence_gaps_{0}, last_sequence_{0};
  /// Highest effective_from_sequence and settings_generation set_param() was acknowledged.
  std::atomic<std::uint64_t> acked_sequence_{0}, acked_generation_{0};
};

}  // namespace semservo::client
