#pragma once
/// The tasks that ship with the task runner. Other modules register theirs the same way:
/// `registry.add({name, description, moves_hardware, reads_devices, params, factory})`.
#include "semservo/tasks/task.hpp"

namespace semservo::tasks {

/// stage-move, stage-read, manipulator-move, manipulator-speed, gripper-open, gripper-close,
/// gripper-force.
core::Status register_device_tasks(TaskRegistry& registry);

/// quality-monitor: SNR of every frame against the quality gate (thesis 3.2).
core::Status register_quality_tasks(TaskRegistry& registry);

}  // namespace semservo::tasks
