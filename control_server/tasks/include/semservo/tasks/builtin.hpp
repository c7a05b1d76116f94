#pragma once
/// The tasks that ship with the task runner. Other modules register theirs the same way:
/// `registry.add(task_info<MyTask>(name, description, access, params))`.
#include <initializer_list>
#include <string>

#include "semservo/tasks/servo_session.hpp"
#include "semservo/tasks/task.hpp"

namespace semservo::tasks {

/// stage-move, stage-read, manipulator-move, manipulator-speed, gripper-open, gripper-close,
/// gripper-force.
core::Status register_device_tasks(TaskRegistry& registry);

/// quality-monitor: SNR of every frame against the quality gate (thesis 3.2).
core::Status register_quality_tasks(TaskRegistry& registry);

/// calibrate-stage, identify-hysteresis, teach, position-fourier, position-photometric (thesis 5).
/// Their calibration, hysteresis models and I* live in `session`, which must outlive the tasks.
core::Status register_servo_tasks(TaskRegistry& registry, ServoSession& session);

/// autofocus, depth and shape-from-focus (thesis chapter 4); they move the focus (lease).
core::Status register_focus_tasks(TaskRegistry& registry);

/// autostigmate, autofocus-stigmate: stigmators (and focus) by line searches of the sharpness.
core::Status register_stigmation_tasks(TaskRegistry& registry);

/// drift-compensation (thesis 3.4): drift trajectory, prediction, optional beam-shift cancel.
core::Status register_drift_tasks(TaskRegistry& registry);

/// pick-and-place (issue L): locate, align, approach, grasp, carry, release, verify with the
/// stage, the manipulator and the gripper under SEM vision and force control.
core::Status register_handling_tasks(TaskRegistry& registry);

/// A task's own voltage range [min_v, max_v] may only narrow the stage's installation limits
/// (the driver's limits_v over `axes`): a wider range is clamped to them and the message
/// returned says so (empty when nothing changed); a range with nothing left inside is refused.
/// The result is rounded inward to whole millivolts, the driver's resolution.
core::Result<std::string> narrow_to_stage_limits(const hw::PiezoStage& stage,
                                                 std::initializer_list<int> axes, double& min_v,
                                                 double& max_v);

/// What a built-in task may use besides frames and SEM parameters (TaskInfo's moves_hardware,
/// reads_devices and holds_imaging).
enum class TaskAccess {
  frames,          ///< frames and SEM parameters only
  reads_devices,   ///< the devices without the lease, to read them
  moves_hardware,  ///< the hardware lease
  holds_imaging,   ///< the lease, and clients may not set SEM parameters while it runs
};

/// How a task is registered: name, one-line description, access, parameters and its factory.
inline TaskInfo task_info(std::string name, std::string description, TaskAccess access,
                          std::vector<ParamSpec> params,
                          std::function<std::unique_ptr<Task>()> make) {
  TaskInfo t;
  t.name = std::move(name);
  t.description = std::move(description);
  t.moves_hardware = access == TaskAccess::moves_hardware || access == TaskAccess::holds_imaging;
  t.reads_devices = access == TaskAccess::reads_devices;
  t.holds_imaging = access == TaskAccess::holds_imaging;
  t.params = std::move(params);
  t.make = std::move(make);
  return t;
}

/// The same for a task type built without arguments, a fresh one per run.
template <class T>
TaskInfo task_info(std::string name, std::string description, TaskAccess access,
                   std::vector<ParamSpec> params) {
  return task_info(std::move(name), std::move(description), access, std::move(params),
                   [] { return std::make_unique<T>(); });
}

/// Adds the tasks in order; stops at the first one the registry refuses.
inline core::Status add_tasks(TaskRegistry& registry, std::vector<TaskInfo> tasks) {
  for (TaskInfo& t : tasks)
    if (auto st = registry.add(std::move(t))) return st;
  return {};
}

/// How a task streaming frames ended: one that runs until cancelled stops normally on a cancel
/// once it has seen a frame (ok then); otherwise `end` as it is.
inline core::Status streaming_end(core::Status end, bool until_cancelled, std::int64_t seen) {
  if (end && end.code == make_error_code(core::Errc::cancelled) && until_cancelled && seen > 0)
    return {};
  return end;
}

}  // namespace semservo::tasks
