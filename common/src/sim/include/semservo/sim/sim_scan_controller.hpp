#pragma once
/// hw::ScanController backed by the simulated World.
#include <memory>

#include "semservo/hw/scan_controller.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {

/// Every parameter of hw::scan_param_specs() (plus "bit_depth") acts on the World.
/// Thread safety: as World (set/get from one thread while another acquires).
class SimScanController final : public hw::ScanController {
 public:
  explicit SimScanController(std::shared_ptr<World> world) : world_(std::move(world)) {}
  std::string name() const override { return "sim"; }
  core::Result<double> get(std::string_view name) const override { return world_->get_param(name); }
  core::Status set(std::string_view name, double value) override {
    return world_->set_param(name, value);
  }
  core::Result<core::FramePtr> acquire() override { return world_->acquire(); }
  std::uint64_t settings_generation() const override { return world_->settings_generation(); }
  std::uint64_t next_sequence() const override { return world_->next_sequence(); }
  const std::shared_ptr<World>& world() const { return world_; }

 private:
  std::shared_ptr<World> world_;
};

}  // namespace semservo::sim
