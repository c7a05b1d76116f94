#pragma once
/// A fake Kleindiek MM3A controller on a pseudo-terminal, speaking the dialect described in
/// mm3a_serial_manipulator.hpp and moving a ManipulatorPlant.
#include <array>
#include <memory>

#include "semservo/hw/plants.hpp"
#include "semservo/hw/pty_fake_device.hpp"

namespace semservo::hw {

class FakeMm3a final : public PtyFakeDevice {
 public:
  explicit FakeMm3a(std::shared_ptr<ManipulatorPlant> plant);
  ~FakeMm3a() override;
  /// Makes the next coarse moves be ignored by the drive (a stalled axis) for tests.
  void set_stalled(bool on);

 protected:
  std::optional<std::string> handle_request(const std::string& request) override;

 private:
  std::shared_ptr<ManipulatorPlant> plant_;
  std::array<long, 3> counters_{};
  std::array<int, 3> amplitude_{40, 40, 40};
  bool stalled_ = false;
};

}  // namespace semservo::hw
