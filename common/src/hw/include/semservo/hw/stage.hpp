#pragma once
/// Positioning roles: a Stage moves in micrometres; a PiezoStage also exposes the amplifier
/// voltages that actually drive an open-loop piezo platform (thesis 5.3.2).
#include <array>

#include "semservo/core/error.hpp"
#include "semservo/hw/device.hpp"

namespace semservo::hw {

/// Closed interval in micrometres.
struct RangeUm {
  double min_um = 0;
  double max_um = 0;
};

/// Voltage limits enforced by a driver before anything is sent: every commanded value is clamped
/// to [min_v, max_v] and no single command moves an output by more than max_step_v.
struct VoltageLimits {
  double min_v = -20.0;
  double max_v = 130.0;
  double max_step_v = 10.0;
};

/// Thread safety: none; one owner drives a stage.
class Stage : public Device {
 public:
  virtual int axis_count() const = 0;
  /// Moves one axis to a position; returns the position actually commanded (after limits).
  virtual core::Result<double> move_to_um(int axis, double position_um) = 0;
  /// Last commanded (open loop) or measured (closed loop) position.
  virtual core::Result<double> position_um(int axis) = 0;
  virtual RangeUm limits_um(int axis) const = 0;
};

/// A piezo platform driven through an amplifier, one output voltage per axis.
class PiezoStage : public Stage {
 public:
  /// Commands an output voltage; out-of-range values are clamped and large moves split into
  /// steps of at most max_step_v. Returns the final voltage commanded. Motion only while enabled.
  virtual core::Result<double> set_voltage_v(int axis, double voltage_v) = 0;
  /// Reads back one output voltage from the amplifier (retried on timeout: reads are safe).
  virtual core::Result<double> voltage_v(int axis) = 0;
  /// Reads back all outputs at once.
  virtual core::Result<std::array<double, 3>> measure_v() = 0;
  /// The installation's limits (what the driver clamps every command to).
  virtual VoltageLimits limits_v(int axis) const = 0;
  /// The amplifier's own range, the outer bound of limits_v (shown beside it).
  virtual VoltageLimits hardware_limits_v(int axis) const { return limits_v(axis); }
  /// Switches an axis between open loop (volts) and closed loop (micrometres, needs a sensor).
  virtual core::Status set_closed_loop(int axis, bool on) = 0;
};

}  // namespace semservo::hw
