#include "semservo/hw/ftg32_daq_gripper.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cmath>

namespace semservo::hw {

using core::Errc;
using core::Error;

FtG32DaqGripper::FtG32DaqGripper(std::shared_ptr<Daq> daq, FtG32Config config)
    : daq_(std::move(daq)), config_(config) {
  const auto r = daq_->ao_range_v();
  if (!(config_.amplifier_gain > 0)) config_.amplifier_gain = 1.0;
  config_.max_actuation_v =
      std::clamp(config_.max_actuation_v, 0.0, r.max_v * config_.amplifier_gain);
}

FtG32DaqGripper::~FtG32DaqGripper() { disconnect(); }

std::string FtG32DaqGripper::name() const { return "FT-G32 gripper on " + daq_->name(); }

Error FtG32DaqGripper::pass(const Error& daq_error) const {
  return {daq_error.code, "FT-G32 gripper: " + daq_error.message()};
}

core::Status FtG32DaqGripper::open_link() {
  if (auto st = daq_->open(); st) return pass(st);
  return {};
}

void FtG32DaqGripper::close_link() { daq_->close(); }

core::Status FtG32DaqGripper::handshake() {
  // Reading the sensor proves the analog input path works before anything moves.
  auto v = daq_->read_analog_v(config_.force_ai_channel);
  if (!v) return pass(v.error());
  return {};
}

core::Result<double> FtG32DaqGripper::set_actuation_v(double voltage_v) {
  if (auto st = require_enabled("actuation"); st) return st;
  if (!std::isfinite(voltage_v))
    return error(Errc::invalid_argument,
                 fmt::format("actuation voltage {} is not finite", voltage_v));
  const double v = std::clamp(voltage_v, 0.0, config_.max_actuation_v);
  if (auto st = daq_->write_analog_v(config_.actuation_ao_channel, v / config_.amplifier_gain); st)
    return pass(st);
  actuation_v_ = v;
  return v;
}

core::Result<double> FtG32DaqGripper::set_opening_um(double opening_um) {
  if (!std::isfinite(opening_um))
    return error(Errc::invalid_argument, fmt::format("opening {} um is not finite", opening_um));
  const double w = std::clamp(opening_um, 0.0, config_.max_opening_um);
  auto v = set_actuation_v(config_.max_actuation_v * std::sqrt(1.0 - w / config_.max_opening_um));
  if (!v) return v.error();
  return commanded_opening_um();
}

double FtG32DaqGripper::commanded_opening_um() const {
  const double r = config_.max_actuation_v > 0 ? actuation_v_ / config_.max_actuation_v : 0.0;
  return config_.max_opening_um * (1.0 - r * r);
}

core::Result<double> FtG32DaqGripper::force_sensor_v() {
  if (auto st = require_connected("force read"); st) return st;
  auto v = daq_->read_analog_v(config_.force_ai_channel);
  if (!v) return pass(v.error());
  return *v;
}

core::Result<double> FtG32DaqGripper::force_un() {
  auto v = force_sensor_v();
  if (!v) return v;
  return (*v - config_.sensor_offset_v) / config_.sensor_v_per_un;
}

core::Status FtG32DaqGripper::tare() {
  auto v = force_sensor_v();
  if (!v) return v.error();
  config_.sensor_offset_v = *v;
  return {};
}

}  // namespace semservo::hw
