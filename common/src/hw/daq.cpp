// The fake DAQ and the NI-DAQmx seam.
#include <fmt/format.h>
#include <algorithm>
#include <cmath>

#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/nidaqmx_daq.hpp"

namespace semservo::hw {

using core::Errc;
using core::Error;

FakeDaq::FakeDaq(std::shared_ptr<GripperPlant> plant, double amplifier_gain)
    : plant_(std::move(plant)), amplifier_gain_(amplifier_gain) {}

core::Status FakeDaq::open() {
  if (unplugged_) return {Errc::unavailable, name() + ": device not found (unplugged?)"};
  open_ = true;
  return {};
}

core::Status FakeDaq::write_analog_v(int ao_channel, double voltage_v) {
  if (unplugged_) return {Errc::unavailable, name() + ": device not found (unplugged?)"};
  if (!open_) return {Errc::failed_precondition, name() + ": not open"};
  if (ao_channel != 0 && ao_channel != 1)
    return {Errc::invalid_argument, fmt::format("{}: no analog output ao{}", name(), ao_channel)};
  const auto r = ao_range_v();
  if (!std::isfinite(voltage_v) || voltage_v < r.min_v || voltage_v > r.max_v)
    return {Errc::out_of_range, fmt::format("{}: ao{} value {} V outside [{}, {}] V", name(),
                                            ao_channel, voltage_v, r.min_v, r.max_v)};
  // 12-bit DAC over 0..5 V.
  const double q = std::round(voltage_v / 5.0 * 4095.0) * 5.0 / 4095.0;
  if (ao_channel == 0) plant_->set_actuation_v(q * amplifier_gain_);
  return {};
}

core::Result<double> FakeDaq::read_analog_v(int ai_channel) {
  if (unplugged_) return Error{Errc::unavailable, name() + ": device not found (unplugged?)"};
  if (!open_) return Error{Errc::failed_precondition, name() + ": not open"};
  if (ai_channel < 0 || ai_channel > 3)
    return Error{Errc::invalid_argument,
                 fmt::format("{}: no differential analog input ai{}", name(), ai_channel)};
  if (ai_channel != 0) return 0.0;
  const double v = std::clamp(plant_->force_sensor_v(), -10.0, 10.0);
  const double lsb = 20.0 / 4096.0;
  return std::round(v / lsb) * lsb;
}

core::Status NiDaqmxDaq::open() {
  return {Errc::unimplemented,
          fmt::format("{}: the NI-DAQmx backend is not built on this platform (see "
                      "semservo/hw/nidaqmx_daq.hpp); use the fake DAQ",
                      name())};
}

core::Status NiDaqmxDaq::write_analog_v(int, double) {
  return {Errc::unimplemented, name() + ": NI-DAQmx backend not built"};
}

core::Result<double> NiDaqmxDaq::read_analog_v(int) {
  return Error{Errc::unimplemented, name() + ": NI-DAQmx backend not built"};
}

}  // namespace semservo::hw
