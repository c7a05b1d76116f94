#include "semservo/hw/plants.hpp"

#include <algorithm>
#include <cmath>

namespace semservo::hw {

namespace {
int checked_axis(int axis) { return std::clamp(axis, 0, 2); }
}  // namespace

InMemoryPiezoPlant::InMemoryPiezoPlant(double um_per_v, double initial_v) : um_per_v_(um_per_v) {
  v_.fill(initial_v);
}

void InMemoryPiezoPlant::set_voltage_v(int axis, double voltage_v) {
  std::lock_guard lock(mu_);
  v_[checked_axis(axis)] = voltage_v;
  history_.emplace_back(axis, voltage_v);
}

double InMemoryPiezoPlant::voltage_v(int axis) const {
  std::lock_guard lock(mu_);
  return v_[checked_axis(axis)];
}

std::optional<double> InMemoryPiezoPlant::position_um(int axis) const {
  std::lock_guard lock(mu_);
  return v_[checked_axis(axis)] * um_per_v_;
}

std::vector<std::pair<int, double>> InMemoryPiezoPlant::history() const {
  std::lock_guard lock(mu_);
  return history_;
}

void InMemoryManipulatorPlant::move_steps(int axis, long steps) {
  std::lock_guard lock(mu_);
  steps_[checked_axis(axis)] += steps;
}

long InMemoryManipulatorPlant::position_steps(int axis) const {
  std::lock_guard lock(mu_);
  return steps_[checked_axis(axis)];
}

InMemoryGripperPlant::InMemoryGripperPlant() : InMemoryGripperPlant(Params{}) {}
InMemoryGripperPlant::InMemoryGripperPlant(Params p) : p_(p) {}

void InMemoryGripperPlant::set_actuation_v(double voltage_v) {
  std::lock_guard lock(mu_);
  v_ = voltage_v;
}

double InMemoryGripperPlant::actuation_v() const {
  std::lock_guard lock(mu_);
  return v_;
}

double InMemoryGripperPlant::opening_locked() const {
  const double r = std::clamp(v_ / p_.max_actuation_v, 0.0, 1.0);
  return p_.max_opening_um * (1.0 - r * r);
}

double InMemoryGripperPlant::opening_um() const {
  std::lock_guard lock(mu_);
  return std::max(opening_locked(), object_um_);
}

double InMemoryGripperPlant::force_sensor_v() const {
  std::lock_guard lock(mu_);
  const double squeeze_um = std::max(0.0, object_um_ - opening_locked());
  return p_.sensor_offset_v + p_.sensor_v_per_un * p_.stiffness_un_per_um * squeeze_um;
}

void InMemoryGripperPlant::set_object_width_um(double w_um) {
  std::lock_guard lock(mu_);
  object_um_ = std::max(0.0, w_um);
}

}  // namespace semservo::hw
