#pragma once
/// The control server: an ImageLink to the image server, and a server for clients (status,
/// frame grab and subscription, parameter passthrough, truth passthrough, tasks via TaskService).
/// Runs its own network thread, so it can be embedded in tests or run as a daemon.
#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <boost/asio/io_context.hpp>

#include "semservo/config/config.hpp"
#include "semservo/control_server/image_link.hpp"
#include "semservo/control_server/task_service.hpp"
#include "semservo/net/server.hpp"

namespace semservo::control_server {

struct ControlServerOptions {
  net::Endpoint listen{"127.0.0.1", 7002};
  net::SessionOptions session;  ///< for client sessions
  ImageLinkOptions link;
  std::string port_file;
  std::chrono::milliseconds shutdown_deadline{2000};
  std::string log_level = "info";
  std::string config_file;  ///< the TOML file, for components with their own tables
  std::shared_ptr<net::Authenticator> authenticator;  ///< null: clients are not authenticated
  /// Without an authenticator only loopback clients are served and a non-loopback listen address
  /// is refused (protected mode); true (--insecure-no-auth) serves anyone who reaches the port.
  bool insecure_no_auth = false;
  net::TlsContextPtr tls;  ///< for client sessions; null: plain TCP
};

/// Applies the [control_server] table of `c` to `opts` (docs/configuration.md); an endpoint that
/// does not parse is an error naming the file or flag it came from.
core::Status apply_config(const config::Config& c, ControlServerOptions& opts);

using TaskServiceFactory =
    std::function<std::unique_ptr<TaskService>(ImageLink&, const ControlServerOptions&)>;

/// Thread safety: start/stop from one thread; accessors from any thread.
class ControlServer final : public net::Service {
 public:
  /// `make_tasks` builds the task service at start(); without one every task envelope is
  /// answered UNIMPLEMENTED. The daemon passes tasks::make_task_service (semservo::task_service).
  explicit ControlServer(ControlServerOptions opts, TaskServiceFactory make_tasks = {});
  ~ControlServer() override;

  core::Result<std::uint16_t> start();
  void stop();

  std::uint16_t port() const { return port_; }
  ImageLink& link() { return *link_; }
  /// The task service (null before start()); the dashboard reaches the task runner through it.
  TaskService* task_service() { return tasks_.get(); }
  std::uint64_t frames_dropped() const { return server_ ? server_->frames_dropped() : 0; }

 private:
  void on_message(const net::SessionPtr& s, net::Envelope&& env) override;
  void on_frame(const core::FramePtr& f);
  void handle_grab(const net::SessionPtr& s, const net::Envelope& env);
  void handle_status(const net::SessionPtr& s, const net::Envelope& env);
  void passthrough(const net::SessionPtr& s, net::Envelope&& env);

  /// A grab waiting for a frame numbered min_sequence or later. For grab{wait_new} the image
  /// server names that frame (the first scanned after the grab reached it); until it has,
  /// `known` is false and no frame answers the grab.
  struct PendingGrab {
    std::weak_ptr<net::Session> session;
    std::uint64_t request_id = 0;
    std::shared_ptr<bool> answered;
    std::uint64_t min_sequence = 0;
    bool known = true;
  };
  void answer_grab(const PendingGrab& g, const core::FramePtr& f);

  ControlServerOptions opts_;
  TaskServiceFactory make_tasks_;
  boost::asio::io_context io_;
  std::unique_ptr<ImageLink> link_;
  std::unique_ptr<net::Server> server_;
  std::unique_ptr<TaskService> tasks_;
  std::thread io_thread_;
  std::uint16_t port_ = 0;
  bool started_ = false, stopped_ = false;
  std::vector<PendingGrab> grabs_;  ///< network thread only
};

}  // namespace semservo::control_server
