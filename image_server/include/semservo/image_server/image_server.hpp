#pragma once
/// The image server: runs a scan backend on an acquisition thread and publishes each frame to
/// every subscriber; answers parameter get/set (validated by the backend), grabs, status,
/// and truth queries (simulator only). Runs its own network thread, so it can be embedded in
/// tests or run as the semservo-image-server daemon.
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <boost/asio/io_context.hpp>

#include "semservo/config/config.hpp"
#include "semservo/core/error.hpp"
#include "semservo/image_server/backend.hpp"
#include "semservo/net/endpoint.hpp"
#include "semservo/net/rate_meter.hpp"
#include "semservo/net/server.hpp"

namespace semservo::image_server {

struct ImageServerOptions {
  net::Endpoint listen{"127.0.0.1", 7001};
  net::SessionOptions session;
  BackendOptions backend;
  bool continuous = true;                        ///< false: scan one frame per grab request
  std::map<std::string, double> initial_params;  ///< applied (validated) before scanning starts
  std::string port_file;                         ///< if set, the bound port is written here
  std::chrono::milliseconds shutdown_deadline{2000};
  std::string log_level = "info";
  std::shared_ptr<net::Authenticator> authenticator;  ///< null: clients are not authenticated
  /// Without an authenticator only loopback clients are served and a non-loopback listen address
  /// is refused (protected mode); true (--insecure-no-auth) serves anyone who reaches the port.
  bool insecure_no_auth = false;
  net::TlsContextPtr tls;  ///< null: plain TCP
};

/// Applies the [image_server] and [scan] tables of `c` to `opts` (docs/configuration.md); an
/// endpoint that does not parse is an error naming the file or flag it came from.
core::Status apply_config(const config::Config& c, ImageServerOptions& opts);

/// Thread safety: start/stop from one thread; the accessors from any thread.
class ImageServer final : public net::Service {
 public:
  ImageServer(ImageServerOptions opts, Backend backend);
  ~ImageServer() override;

  /// Applies initial parameters, binds, starts the network and acquisition threads.
  /// Returns the bound port.
  core::Result<std::uint16_t> start();
  /// Stops accepting, stops scanning, flushes in-flight writes within the deadline, joins.
  void stop();

  std::uint16_t port() const { return port_; }
  std::uint64_t frames_acquired() const { return frames_acquired_.load(); }
  std::uint64_t frames_dropped() const;
  hw::ScanController& scan() { return *backend_.scan; }

 private:
  void on_message(const net::SessionPtr& s, net::Envelope&& env) override;
  void acquisition_loop();
  void handle_truth(const net::SessionPtr& s, const net::Envelope& env);
  void handle_get(const net::SessionPtr& s, const net::Envelope& env);
  void handle_set(const net::SessionPtr& s, const net::Envelope& env);
  void handle_grab(const net::SessionPtr& s, const net::Envelope& env);
  void handle_status(const net::SessionPtr& s, const net::Envelope& env);

  /// A grab{wait_new} waiting for a fresh frame: one numbered min_sequence or later (its scan
  /// started after the request arrived) with settings_generation >= min_generation.
  struct PendingGrab {
    std::weak_ptr<net::Session> session;
    std::uint64_t request_id = 0;
    std::shared_ptr<std::atomic<bool>> answered;
    std::uint64_t min_sequence = 0;
    std::uint64_t min_generation = 0;
    bool header_only = false;
  };
  void answer_grab(const PendingGrab& g, const core::FramePtr& frame);

  ImageServerOptions opts_;
  Backend backend_;
  boost::asio::io_context io_;
  std::unique_ptr<net::Server> server_;
  std::thread io_thread_, acq_thread_;
  std::uint16_t port_ = 0;
  std::atomic<bool> stopping_{false};
  std::atomic<std::uint64_t> frames_acquired_{0};
  net::RateMeter rate_;

  mutable std::mutex m_;  ///< guards latest_, grabs_, single_requests_
  std::condition_variable cv_;
  core::FramePtr latest_;
  std::vector<PendingGrab> grabs_;
  std::uint64_t single_requests_ = 0;
  std::string last_error_;
  bool connection_dropped_ = false;  ///< acquisition thread only: the fault plan's drop happened
};

}  // namespace semservo::image_server
