#pragma once
// Rig for the fault-injection tests: an image server (synthetic backend) and a control server
// with the real task service (task runner, run directories, devices from a TOML file), both
// in-process on ephemeral loopback ports, and a client that collects task results.
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include <fmt/format.h>
#include <unistd.h>
#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/tasks/service.hpp"

namespace semservo::faults {

namespace fs = std::filesystem;
namespace pb = semservo::v1;
using namespace std::chrono_literals;

struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& tag) {
    static int n = 0;
    path =
        fs::temp_directory_path() / fmt::format("semservo-faults-{}-{}-{}", tag, ::getpid(), ++n);
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

/// Polls `pred` every 5 ms until true or `timeout`.
inline bool eventually(const std::function<bool()>& pred,
                       std::chrono::milliseconds timeout = 5000ms) {
  const auto until = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < until) {
    if (pred()) return true;
    std::this_thread::sleep_for(5ms);
  }
  return pred();
}

/// Collects the TaskResult and TaskProgress messages pushed to a client.
class TaskEvents {
 public:
  void attach(client::Client& c) {
    c.set_message_handler([this](const net::Envelope& e) {
      std::lock_guard lk(m_);
      if (e.has_task_result()) results_[e.task_result().run_id()] = e.task_result();
      if (e.has_task_progress()) ++progress_[e.task_progress().run_id()];
      cv_.notify_all();
    });
  }
  std::optional<pb::TaskResult> wait(const std::string& run_id, std::chrono::milliseconds timeout) {
    std::unique_lock lk(m_);
    cv_.wait_for(lk, timeout, [&] { return results_.count(run_id) > 0; });
    auto it = results_.find(run_id);
    if (it == results_.end()) return std::nullopt;
    return it->second;
  }
  int progress(const std::string& run_id) {
    std::lock_guard lk(m_);
    return progress_[run_id];
  }

 private:
  std::mutex m_;
  std::condition_variable cv_;
  std::map<std::string, pb::TaskResult> results_;
  std::map<std::string, int> progress_;
};

struct RigConfig {
  std::string devices_toml;  ///< body of the [devices] table
  fs::path runs_dir;         ///< empty: <tmp>/runs
  int width = 96, height = 96;
  double dwell_ns = 200;  ///< real-time synthetic scan: ~2 ms per frame at 96 x 96
};

class FaultRig {
 public:
  explicit FaultRig(RigConfig c) : cfg_(std::move(c)), tmp_("rig") {
    if (cfg_.runs_dir.empty()) cfg_.runs_dir = tmp_.path / "runs";
    config_file_ = tmp_.path / "semservo.toml";
    std::ofstream f(config_file_);
    f << "[runs]\ndir = \"" << cfg_.runs_dir.string() << "\"\n";
    if (!cfg_.devices_toml.empty()) f << "[devices]\n" << cfg_.devices_toml << "\n";
  }
  ~FaultRig() {
    clients_.clear();
    test::stop_rig(control_, image_, {});  // tmp_ removes the folder after the members
  }

  void start_image_server() {
    image_server::ImageServerOptions o;
    o.listen = {"127.0.0.1", image_port_};
    o.backend.real_time = true;
    o.initial_params = {
        {"width", cfg_.width}, {"height", cfg_.height}, {"dwell_ns", cfg_.dwell_ns}};
    o.shutdown_deadline = 300ms;
    image_ = std::make_unique<image_server::ImageServer>(o, image_server::make_backend(o.backend));
    auto p = image_->start();
    REQUIRE(p.ok());
    image_port_ = *p;
  }
  void stop_image_server() {
    if (image_) image_->stop();
    image_.reset();
  }

  /// Starts the control server; returns the task service's startup error, if any.
  void start_control_server() {
    control_server::ControlServerOptions o;
    o.listen = {"127.0.0.1", 0};
    o.link.image_server = {"127.0.0.1", image_port_};
    o.link.backoff_initial = 20ms;
    o.link.backoff_max = 200ms;
    o.shutdown_deadline = 300ms;
    o.config_file = config_file_.string();
    control_ = std::make_unique<control_server::ControlServer>(
        o,
        [this](control_server::ImageLink& link, const control_server::ControlServerOptions& opts)
            -> std::unique_ptr<control_server::TaskService> {
          auto s = tasks::make_runner_task_service(link, opts);
          if (!s) {
            service_error_ = s.error().message();
            return nullptr;  // the control server then answers task requests with UNIMPLEMENTED
          }
          return std::move(*s);
        });
    auto p = control_->start();
    REQUIRE(p.ok());
    control_port_ = *p;
    // Tests begin once the link to a running image server is up, not while it still connects.
    if (image_) REQUIRE(eventually([&] { return control_->link().connected(); }, 10000ms));
  }

  client::Client& client() {
    auto c = std::make_unique<client::Client>();
    REQUIRE_FALSE(c->connect("127.0.0.1", control_port_));
    auto& ref = *c;
    events_.attach(ref);
    clients_.push_back(std::move(c));
    return ref;
  }

  /// Starts a task; the TaskStarted reply or the refusal Status.
  static net::Envelope start_task(client::Client& c, const std::string& task,
                                  const std::map<std::string, pb::Value>& params = {}) {
    net::Envelope e;
    e.mutable_task_request()->set_task(task);
    for (const auto& [k, v] : params) (*e.mutable_task_request()->mutable_params())[k] = v;
    auto r = c.request(e, 5s);
    REQUIRE(r.ok());
    return *r;
  }

  /// True when the control server answers a status request promptly.
  bool control_alive() {
    client::Client c;
    if (c.connect("127.0.0.1", control_port_, 2000ms)) return false;
    auto s = c.status();
    return s.ok();
  }

  TaskEvents& events() { return events_; }
  image_server::ImageServer* image_server() { return image_.get(); }
  control_server::ControlServer* control_server() { return control_.get(); }
  const std::string& service_error() const { return service_error_; }
  const fs::path& runs_dir() const { return cfg_.runs_dir; }
  const fs::path& tmp() const { return tmp_.path; }

 private:
  RigConfig cfg_;
  TempDir tmp_;
  fs::path config_file_;
  std::unique_ptr<image_server::ImageServer> image_;
  std::unique_ptr<control_server::ControlServer> control_;
  std::vector<std::unique_ptr<client::Client>> clients_;
  TaskEvents events_;
  std::uint16_t image_port_ = 0, control_port_ = 0;
  std::string service_error_;
};

inline pb::Value integer(std::int64_t v) {
  pb::Value x;
  x.set_integer(v);
  return x;
}
inline pb::Value number(double v) {
  pb::Value x;
  x.set_number(v);
  return x;
}
inline pb::Value flag(bool v) {
  pb::Value x;
  x.set_flag(v);
  return x;
}
inline pb::Value text(std::string v) {
  pb::Value x;
  x.set_text(std::move(v));
  return x;
}

}  // namespace semservo::faults
