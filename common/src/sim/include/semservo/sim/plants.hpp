#pragma once
/// Adapters that let the fake devices act on the simulated World: a fake NV 40/3 wired to
/// SimPiezoPlant moves the specimen under the beam; the MM3A and the gripper likewise.
#include <atomic>
#include <memory>

#include "semservo/hw/plants.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {

/// Thread safety: World's methods lock; these adapters hold no state of their own.
class SimPiezoPlant final : public hw::PiezoPlant {
 public:
  explicit SimPiezoPlant(std::shared_ptr<World> world) : world_(std::move(world)) {}
  void set_voltage_v(int axis, double v) override { world_->set_stage_voltage_v(axis, v); }
  double voltage_v(int axis) const override { return world_->stage_voltage_v(axis); }
  /// The TRITOR in the thesis has no position sensor: no closed loop.
  std::optional<double> position_um(int) const override { return std::nullopt; }

 private:
  std::shared_ptr<World> world_;
};

class SimManipulatorPlant final : public hw::ManipulatorPlant {
 public:
  explicit SimManipulatorPlant(std::shared_ptr<World> world) : world_(std::move(world)) {}
  void move_steps(int axis, long steps) override { world_->move_manipulator_steps(axis, steps); }

 private:
  std::shared_ptr<World> world_;
};

class SimGripperPlant final : public hw::GripperPlant {
 public:
  explicit SimGripperPlant(std::shared_ptr<World> world) : world_(std::move(world)) {}
  void set_actuation_v(double v) override {
    world_->set_gripper_voltage_v(v);
    v_.store(v);
  }
  double actuation_v() const override { return v_.load(); }
  double force_sensor_v() const override { return world_->gripper_force_sensor_v(); }

 private:
  std::shared_ptr<World> world_;
  std::atomic<double> v_{0.0};
};

}  // namespace semservo::sim
