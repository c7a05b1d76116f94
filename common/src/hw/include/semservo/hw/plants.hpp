#pragma once
/// The narrow physical interfaces the fake devices act on. A fake amplifier drives a PiezoPlant;
/// the simulator implements these to move its specimen, tests use the in-memory plants below.
#include <array>
#include <mutex>
#include <optional>
#include <vector>

namespace semservo::hw {

/// Piezo actuators behind an amplifier. Thread safety: implementations must be thread-safe
/// (a fake calls them from its serial thread while the simulator reads them).
class PiezoPlant {
 public:
  virtual ~PiezoPlant() = default;
  virtual void set_voltage_v(int axis, double voltage_v) = 0;
  virtual double voltage_v(int axis) const = 0;
  /// Measured position when the platform has a sensor (closed-loop amplifiers), else nullopt.
  virtual std::optional<double> position_um(int axis) const { return std::nullopt; }
};

/// Stick-slip axes. Thread safety: implementations must be thread-safe.
class ManipulatorPlant {
 public:
  virtual ~ManipulatorPlant() = default;
  virtual void move_steps(int axis, long steps) = 0;
};

/// Gripper jaws and force sensor; voltages are the actuation voltage at the gripper (after the
/// amplifier) and the sensor output. Thread safety: implementations must be thread-safe.
class GripperPlant {
 public:
  virtual ~GripperPlant() = default;
  virtual void set_actuation_v(double voltage_v) = 0;
  virtual double actuation_v() const = 0;
  virtual double force_sensor_v() const = 0;
};

/// Records every voltage it receives; positions follow a linear gain (no hysteresis).
/// Thread safety: all methods lock.
class InMemoryPiezoPlant final : public PiezoPlant {
 public:
  explicit InMemoryPiezoPlant(double um_per_v = 100.0 / 150.0, double initial_v = 0.0);
  void set_voltage_v(int axis, double voltage_v) override;
  double voltage_v(int axis) const override;
  std::optional<double> position_um(int axis) const override;
  /// Every (axis, voltage) ever set, in order.
  std::vector<std::pair<int, double>> history() const;

 private:
  mutable std::mutex mu_;
  double um_per_v_;
  std::array<double, 3> v_{};
  std::vector<std::pair<int, double>> history_;
};

/// Integrates steps per axis. Thread safety: all methods lock.
class InMemoryManipulatorPlant final : public ManipulatorPlant {
 public:
  void move_steps(int axis, long steps) override;
  long position_steps(int axis) const;

 private:
  mutable std::mutex mu_;
  std::array<long, 3> steps_{};
};

/// Normally-open comb-drive jaws that close with the actuation voltage (electrostatic force grows
/// with V^2): opening = max_opening * (1 - (v / max_v)^2), the model the simulator uses. When the
/// commanded opening is narrower than an object between the jaws, the sensor reads
/// stiffness * (object - opening) through a linear sensitivity.
/// All numbers are assumptions: the FT-G32 datasheet was not available.
/// Thread safety: all methods lock.
class InMemoryGripperPlant final : public GripperPlant {
 public:
  struct Params {
    double max_opening_um = 30.0;
    double max_actuation_v = 150.0;
    double stiffness_un_per_um = 2.0;
    double sensor_v_per_un = 0.02;
    double sensor_offset_v = 0.0;
  };
  InMemoryGripperPlant();
  explicit InMemoryGripperPlant(Params p);
  void set_actuation_v(double voltage_v) override;
  double actuation_v() const override;
  double force_sensor_v() const override;
  /// Places an object between the jaws (0 = none).
  void set_object_width_um(double w_um);
  double opening_um() const;

 private:
  double opening_locked() const;
  mutable std::mutex mu_;
  Params p_;
  double v_ = 0;
  double object_um_ = 0;
};

}  // namespace semservo::hw
