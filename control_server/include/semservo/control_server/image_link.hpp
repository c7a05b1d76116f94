#pragma once
/// The control server's link to the image server: keeps connecting (bounded exponential
/// backoff), subscribes to frames, holds the latest frame and frame statistics, and passes
/// parameter and truth requests through. Tasks use it to wait for a frame scanned after their
/// last command (sequence > N or settings_generation >= G).
///
/// Thread safety: every public member is safe from any thread. The blocking members
/// (wait_for_frame, get_param, set_param, truth_json, request) must not be called on the
/// control server's network thread; call async_request there.
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <stop_token>
#include <string>

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>
#include <boost/asio/steady_timer.hpp>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/net/connection.hpp"
#include "semservo/net/rate_meter.hpp"

namespace semservo::control_server {

struct ImageLinkOptions {
  net::Endpoint image_server{"127.0.0.1", 7001};
  net::SessionOptions session;
  std::chrono::milliseconds connect_timeout{2000};
  std::chrono::milliseconds backoff_initial{100};  ///< first retry delay, doubled per failure
  std::chrono::milliseconds backoff_max{5000};     ///< retry delay cap
  std::chrono::milliseconds request_timeout{5000};
  std::uint32_t queue_depth = 4;  ///< frames the image server may queue for us
  /// Answers the image server's auth challenge; empty: no key.
  std::function<core::Result<v1::AuthRequest>(const std::string&)> authenticate;
  /// Non-null: TLS to the image server, its certificate checked for `tls_server_name` (empty:
  /// the host of image_server).
  net::TlsContextPtr tls;
  std::string tls_server_name;
};

class ImageLink {
 public:
  /// Called on the network thread for every frame received; must not block.
  using FrameListener = std::function<void(const core::FramePtr&)>;

  struct Stats {
    bool connected = false;
    std::string image_server;  ///< HOST:PORT
    std::uint64_t frames_received = 0;
    std::uint64_t reconnects = 0;     ///< successful connections after the first
    std::uint64_t sequence_gaps = 0;  ///< frames the image server scanned that never reached us
    double frame_rate_hz = 0;
    std::string last_error;  ///< why the link is (or last was) down
  };

  ImageLink(boost::asio::any_io_executor ex, ImageLinkOptions opts);
  ~ImageLink();

  /// Starts connecting in the background; returns at once.
  void start();
  /// Stops reconnecting and closes the link.
  void stop();

  int add_frame_listener(FrameListener l);
  void remove_frame_listener(int id);

  core::FramePtr latest() const;
  Stats stats() const;
  bool connected() const { return connected_.load(); }

  /// Blocks until a frame with sequence > after_sequence and settings_generation >=
  /// min_generation arrives (the latest frame counts if it qualifies); timeout otherwise,
  /// cancelled as soon as `stop` is requested.
  core::Result<core::FramePtr> wait_for_frame(std::uint64_t after_sequence,
                                              std::uint64_t min_generation,
                                              std::chrono::milliseconds timeout,
                                              std::stop_token stop = {});
  /// Sets a SEM parameter; the reply carries effective_from_sequence and settings_generation.
  core::Result<v1::SetParamReply> set_param(const std::string& name, double value);
  core::Result<v1::GetParamReply> get_param(const std::string& name);
  /// Ground truth JSON from a simulator backend (FAILED_PRECONDITION otherwise).
  core::Result<std::string> truth_json();

  /// Sends any request to the image server; `done` gets the reply (a Status reply becomes an
  /// Error). Callable from any thread; `done` runs on the network thread.
  void async_request(net::Envelope env, std::function<void(core::Result<net::Envelope>)> done);
  /// As above with its own reply timeout (a grab may wait longer than request_timeout).
  void async_request(net::Envelope env, std::chrono::milliseconds timeout,
                     std::function<void(core::Result<net::Envelope>)> done);
  /// Blocking form of async_request().
  core::Result<net::Envelope> request(net::Envelope env);

 private:
  boost::asio::awaitable<void> run();
  void on_frame(net::Envelope&& env);
  void on_frame(core::FramePtr f);
  core::Error not_connected() const;

  boost::asio::any_io_executor ex_;
  ImageLinkOptions opts_;
  boost::asio::steady_timer closed_timer_;
  boost::asio::steady_timer backoff_timer_;
  std::atomic<bool> stopping_{false}, connected_{false}, started_{false};
  net::ConnectionPtr conn_;  ///< network thread only

  mutable std::mutex m_;
  std::condition_variable_any frame_cv_;  ///< _any: waits also wake on a stop_token
  core::FramePtr latest_;
  std::map<int, FrameListener> listeners_;
  int next_listener_ = 1;
  Stats stats_;
  bool ever_connected_ = false;
  std::uint64_t link_losses_ = 0;  ///< connections lost so far (guarded by m_)
  net::RateMeter rate_;
};

}  // namespace semservo::control_server
