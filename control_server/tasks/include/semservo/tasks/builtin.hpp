#pragma once
/// The tasks that ship with the task runner. Other modules register theirs the same way:
/// `registry.add({name, description, moves_hardware, reads_devices, params, factory})`.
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

/// drift-compensation (thesis 3.4): drift trajectory, prediction, optional beam-shift cancel.
core::Status register_drift_tasks(TaskRegistry& registry);

/// A task's own voltage range [min_v, max_v] may only narrow the stage's installation limits
/// (the driver's limits_v over `axes`): a wider range is clamped to them and the message
/// returned says so (empty when nothing changed); a range with nothing left inside is refused.
/// The result is rounded inward to whole millivolts, the driver's resolution.
core::Result<std::string> narrow_to_stage_limits(const hw::PiezoStage& stage,
                                                 std::initializer_list<int> axes, double& min_v,
                                                 double& max_v);

}  // namespace semservo::tasks
