#pragma once
/// A force-sensing microgripper (FemtoTools FT-G32): actuation voltage opens the jaws, a sensor
/// voltage reports the gripping force.
#include "semservo/core/error.hpp"
#include "semservo/hw/device.hpp"

namespace semservo::hw {

/// Thread safety: none; one owner drives a gripper.
class Gripper : public Device {
 public:
  /// Opens the jaws to a width (clamped to [0, max_opening_um()]); returns the width commanded.
  /// Motion only while enabled.
  virtual core::Result<double> set_opening_um(double opening_um) = 0;
  /// Width corresponding to the last commanded actuation voltage.
  virtual double commanded_opening_um() const = 0;
  virtual double max_opening_um() const = 0;
  /// Commands the actuation voltage directly (clamped to the configured range).
  virtual core::Result<double> set_actuation_v(double voltage_v) = 0;
  /// Raw force-sensor voltage.
  virtual core::Result<double> force_sensor_v() = 0;
  /// Force from the sensor voltage through the configured sensitivity.
  virtual core::Result<double> force_un() = 0;
};

}  // namespace semservo::hw
