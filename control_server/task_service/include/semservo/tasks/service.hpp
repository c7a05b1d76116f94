#pragma once
/// The control server's task service: the task runner behind the control server's task seam.
/// Reads the shared TOML config ([auth], [runs], [devices], [tasks.*]), opens the configured
/// devices, registers every built-in task, checks each request against the client's role, and
/// streams progress and results to every client watching a run.
#include <memory>

#include "semservo/config/config.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/control_server/task_service.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::tasks {

/// Adapts the control server's ImageLink to what tasks see.
class ImageLinkFrameSource final : public FrameSource {
 public:
  explicit ImageLinkFrameSource(control_server::ImageLink& link) : link_(link) {}
  core::FramePtr latest() override { return link_.latest(); }
  core::Result<core::FramePtr> wait_frame(std::uint64_t after_sequence,
                                          std::uint64_t min_generation,
                                          std::chrono::milliseconds timeout,
                                          std::stop_token stop) override;
  core::Result<double> get_param(const std::string& name) override;
  std::uint64_t next_scan_sequence() override;
  core::Result<ParamChange> set_param(const std::string& name, double value) override;

 private:
  control_server::ImageLink& link_;
};

/// Hook for modules that bring their own tasks (autofocus, drift, servoing, ...).
using TaskRegistration = core::Status (*)(TaskRegistry&);
/// Adds a registration function run by every task service built afterwards.
void add_task_registration(TaskRegistration fn);

/// The NV 40/3 driver's configuration for [devices]: the installation limits per axis.
hw::Nv40Config nv40_config(const config::Config::Devices& devices);

/// Builds the service; errors (unreadable config, device that does not answer) name the cause.
core::Result<std::unique_ptr<control_server::TaskService>> make_runner_task_service(
    control_server::ImageLink& link, const control_server::ControlServerOptions& opts);

/// The control server's task service as ControlServer's factory (what the daemon runs): as
/// make_runner_task_service(), but an error is thrown as std::runtime_error naming the cause.
std::unique_ptr<control_server::TaskService> make_task_service(
    control_server::ImageLink& link, const control_server::ControlServerOptions& opts);

/// The TaskRunner inside a running service (for the dashboard); null for other services.
TaskRunner* runner_of(control_server::TaskService& service);

}  // namespace semservo::tasks
