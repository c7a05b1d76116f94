#pragma once
/// What the servo tasks keep between runs in one control server (thesis chapter 5): a session
/// goes calibrate-stage -> identify-hysteresis -> teach -> position-*, each run leaving its
/// result here for the next (and in its own run directory). The task service owns it.
#include <cstdint>
#include <mutex>
#include <optional>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semservo/control/hysteresis.hpp"
#include "semservo/control/servo.hpp"

namespace semservo::tasks {

/// Thread safety: every member may be called from any task thread.
class ServoSession {
 public:
  /// I* as teach recorded it.
  struct Desired {
    cv::Mat image;  ///< CV_32F
    std::uint64_t sequence = 0;
    Eigen::Vector2d v = Eigen::Vector2d::Zero();  ///< stage voltages at teach
    double pixel_nm = 0;
  };

  std::optional<control::StageImageCalibration> calibration() const;
  void set_calibration(const control::StageImageCalibration& c);

  /// The identified hysteresis model of stage axis 0 (x) or 1 (y), if any.
  std::optional<control::HysteresisModel> model(int axis) const;
  void set_model(int axis, const control::HysteresisModel& m);

  /// A copy of I* (its own pixels), if taught.
  std::optional<Desired> desired() const;
  void set_desired(Desired d);

 private:
  mutable std::mutex mu_;
  std::optional<control::StageImageCalibration> calibration_;
  std::optional<control::HysteresisModel> model_[2];
  std::optional<Desired> desired_;
};

}  // namespace semservo::tasks
