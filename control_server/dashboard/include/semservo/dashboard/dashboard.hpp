#pragma once
/// The web dashboard of the control server: an HTTP + WebSocket server (Boost.Beast) on its own
/// port that serves the page (live image with SNR and drift overlays, live charts of the running
/// task, start/cancel of tasks, manual stage, manipulator and gripper controls) and a small JSON
/// API behind it. It logs in with the daemons' pre-shared keys (HMAC-SHA256 challenge-response
/// computed in the browser, so the key never crosses the wire), then a session cookie; every
/// request is checked against the key's role with the same rules as the client protocol.
#include <chrono>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "semservo/auth/auth.hpp"
#include "semservo/config/config.hpp"
#include "semservo/core/error.hpp"
#include "semservo/net/endpoint.hpp"

namespace semservo::control_server {
class ImageLink;
}
namespace semservo::tasks {
class TaskRunner;
}

namespace semservo::dashboard {

struct DashboardOptions {
  net::Endpoint listen{"127.0.0.1", 7003};  ///< port 0 = ephemeral
  std::filesystem::path web_root;           ///< the page and the bundled chart library
  /// Accepted keys; empty = no authentication (every browser is admin, as for the daemons).
  std::vector<auth::Key> keys;
  auth::RateLimitOptions limits;
  /// Without keys only loopback browsers are served and a non-loopback listen address is refused
  /// (protected mode, as for the daemons); true (--insecure-no-auth) lifts both.
  bool insecure_no_auth = false;
  std::chrono::seconds session_ttl{8 * 3600};
  std::chrono::seconds challenge_ttl{60};
  double max_fps = 10;     ///< live image updates sent per second at most
  int max_image_px = 640;  ///< longest side of the image sent to the browser
  std::string port_file;   ///< write the bound port here
};

/// Where this build put the page (the build tree's copy).
std::filesystem::path default_web_root();

/// Options from the configuration's [dashboard] table (listen, web_root) and [auth]
/// (credentials, max_failures, lockout_s). nullopt: the dashboard is disabled (listen = "").
/// A credentials file readable by others is refused.
core::Result<std::optional<DashboardOptions>> load_dashboard_options(const config::Config& cfg);

/// Thread safety: start/stop from one thread. Runs its own network thread and worker pool.
class Dashboard {
 public:
  /// `runner` may be null (a control server without a task runner): the task API then answers
  /// 503 and the page shows the live image only.
  Dashboard(DashboardOptions options, control_server::ImageLink& link, tasks::TaskRunner* runner);
  ~Dashboard();
  Dashboard(const Dashboard&) = delete;
  Dashboard& operator=(const Dashboard&) = delete;

  /// Binds and starts serving; returns the bound port or why it could not listen.
  core::Result<std::uint16_t> start();
  void stop();
  std::uint16_t port() const;

 private:
  struct Impl;
  std::shared_ptr<Impl> impl_;
};

}  // namespace semservo::dashboard
