#pragma once
// The servo tasks' shared parts (thesis chapter 5): the stage as they drive it (ServoRig), their
// common parameters, quality gate and registration helper. Private to semservo::tasks.
#include <array>
#include <chrono>
#include <functional>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semservo/control/hysteresis.hpp"
#include "semservo/hw/stage.hpp"
#include "semservo/tasks/fresh_frame_gate.hpp"
#include "semservo/tasks/servo_session.hpp"
#include "semservo/tasks/task.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::tasks::servo {

using Eigen::Vector2d;

constexpr double kUnset = std::numeric_limits<double>::quiet_NaN();

cv::Mat to_float(const core::Frame& f);

/// The stage as the servo tasks drive it: two axes in volts, every command clamped to the
/// task's limits (the driver clamps again to its own), with per-axis hysteresis compensators
/// that follow every voltage sent (the session's identified models, else linear), and a
/// fresh-frame gate: after a move only frames scanned after the command plus the settle time
/// are handed out.
class ServoRig {
 public:
  ServoRig(TaskContext& ctx, const ServoSession& session);

  core::Status open();

  /// Sends both axis voltages (clamped); returns what was commanded.
  core::Result<Vector2d> set_v(const Vector2d& v_in);
  /// Moves to an absolute displacement in model micrometres through the hysteresis inverses.
  core::Result<Vector2d> move_to_um(const Vector2d& d_um);

  Vector2d predicted_um() const { return {comp_[0]->predicted_um(), comp_[1]->predicted_um()}; }
  std::pair<Vector2d, Vector2d> reachable_um() const;
  Vector2d voltages() const { return voltage_; }
  bool identified(int axis) const { return identified_[axis]; }

  /// A frame scanned entirely after the last command settled (or after open()), within
  /// frame_timeout_ms. Waits in short slices so a cancel stops the task at once.
  ///
  /// Scan starts advance with sequence numbers in a live stream, so a frame newer than the one in
  /// progress at the move must have started its scan after the newest frame of that moment and
  /// after the last frame handed out. One that did not repeats an earlier scan (a frozen image
  /// stream, as the simulator's [[freeze]] makes): it is skipped and counted and does not extend
  /// the wait. max_repeated_frames repeats in a row, or any repeat and no fresh frame within
  /// frame_timeout_ms, end the wait with "frozen image stream" (unavailable, which every task
  /// returns at once: no further command); no frame at all ends it with a timeout.
  core::Result<core::FramePtr> fresh_frame();

 private:
  TaskContext& ctx_;
  const ServoSession& session_;
  hw::PiezoStage* stage_ = nullptr;
  std::optional<control::PiCompensator> comp_[2];
  Vector2d voltage_ = Vector2d::Zero();
  bool identified_[2] = {false, false};
  double min_v_ = -20, max_v_ = 130;
  std::chrono::milliseconds settle_{0}, timeout_{3000};
  FreshFrameGate fresh_;
};

/// A servo task that works on the rig from its first line: run_on() gets it opened.
class RigTask : public Task {
 public:
  explicit RigTask(ServoSession& session) : session_(session) {}
  core::Status run(TaskContext& ctx) final {
    ServoRig rig(ctx, session_);
    if (auto st = rig.open()) return st;
    return run_on(ctx, rig);
  }

 protected:
  virtual core::Status run_on(TaskContext& ctx, ServoRig& rig) = 0;
  ServoSession& session_;
};

/// min_v, max_v, settle_ms, frame_timeout_ms, max_repeated_frames, min_snr_db.
std::vector<ParamSpec> rig_params();
/// `v` followed by rig_params().
std::vector<ParamSpec> with_rig(std::vector<ParamSpec> v);

/// The servo tasks' quality gate: the control server's ([quality] of its config) or, with
/// min_snr_db set, the default structure criterion plus that SNR floor.
QualityGate servo_gate(TaskContext& ctx);

/// The shift of `cur` against the correlator's reference (px), NaN with the reason in `why` when
/// registration refuses it.
Vector2d registration_shift(vision::PhaseCorrelator& pc, const cv::Mat& cur, std::string* why);

/// A servo task's registration: it moves the stage and holds the imaging parameters.
TaskInfo servo_task_info(std::string name, std::string description, std::vector<ParamSpec> params,
                         std::function<std::unique_ptr<Task>()> make);

/// calibrate-stage, identify-hysteresis (servo_calibration.cpp).
core::Status register_calibration_tasks(TaskRegistry& reg, ServoSession& session);
/// teach, position-fourier, position-photometric (servo_positioning.cpp).
core::Status register_positioning_tasks(TaskRegistry& reg, ServoSession& session);

}  // namespace semservo::tasks::servo
