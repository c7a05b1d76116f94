#pragma once
/// A stick-slip micromanipulator (Kleindiek MM3A): open-loop steps per axis, step counters as
/// the only readback.
#include <array>

#include "semservo/core/error.hpp"
#include "semservo/hw/device.hpp"

namespace semservo::hw {

/// Thread safety: none; one owner drives a manipulator.
class Manipulator : public Device {
 public:
  virtual int axis_count() const = 0;
  /// Moves one axis by a signed number of coarse steps (clamped to the per-command maximum);
  /// returns the steps actually commanded. Motion only while enabled.
  virtual core::Result<long> move_steps(int axis, long steps) = 0;
  /// The controller's step counters, one per axis.
  virtual core::Result<std::array<long, 3>> counters() = 0;
  virtual core::Status reset_counters() = 0;
  /// Step amplitude 1..80 (controller units) for both directions.
  virtual core::Status set_amplitude(int axis, int amplitude) = 0;
};

}  // namespace semservo::hw
