#pragma once
/// Adapters that let the fake devices act on the simulated World: a fake NV 40/3 wired to
/// SimPiezoPlant moves the specimen under the beam; the MM3A and the gripper likewise.
#include <atomic>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "semservo/hw/column.hpp"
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

/// The column parameters of the World (World::get_param/set_param: magnification, wd_mm,
/// beam_kv, ...), for the fake RemCon32. The World has no blanking or external-scan switch:
/// "blanked" and "external_scan" are kept here (0/1) and change nothing in the rendered frames.
class WorldColumnPlant final : public hw::ColumnPlant {
 public:
  explicit WorldColumnPlant(std::shared_ptr<World> world) : world_(std::move(world)) {}
  core::Result<double> get(std::string_view name) const override {
    std::lock_guard lock(mu_);
    if (auto it = local_.find(name); it != local_.end()) return it->second;
    return world_->get_param(name);
  }
  core::Status set(std::string_view name, double value) override {
    std::lock_guard lock(mu_);
    if (auto it = local_.find(name); it != local_.end()) {
      if (value != 0 && value != 1)
        return {core::Errc::out_of_range, std::string(name) + ": value must be 0 or 1"};
      it->second = value;
      return {};
    }
    return world_->set_param(name, value);
  }

 private:
  std::shared_ptr<World> world_;
  mutable std::mutex mu_;
  std::map<std::string, double, std::less<>> local_{{"blanked", 0.0}, {"external_scan", 0.0}};
};

}  // namespace semservo::sim
