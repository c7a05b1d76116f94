#include "semservo/tasks/servo_session.hpp"

namespace semservo::tasks {

std::optional<control::StageImageCalibration> ServoSession::calibration() const {
  std::lock_guard lk(mu_);
  return calibration_;
}

void ServoSession::set_calibration(const control::StageImageCalibration& c) {
  std::lock_guard lk(mu_);
  calibration_ = c;
}

std::optional<control::HysteresisModel> ServoSession::model(int axis) const {
  std::lock_guard lk(mu_);
  return model_[axis];
}

void ServoSession::set_model(int axis, const control::HysteresisModel& m) {
  std::lock_guard lk(mu_);
  model_[axis] = m;
}

std::optional<ServoSession::Desired> ServoSession::desired() const {
  std::lock_guard lk(mu_);
  if (!desired_) return std::nullopt;
  Desired d = *desired_;
  d.image = desired_->image.clone();
  return d;
}

void ServoSession::set_desired(Desired d) {
  std::lock_guard lk(mu_);
  desired_ = std::move(d);
}

}  // namespace semservo::tasks
