#pragma once
/// An in-process fake of an NI USB-6008 wired to a gripper amplifier: AO0 writes (0..5 V) times the
/// amplifier gain drive a GripperPlant's actuation, AI0 reads
/// return its force-sensor voltage quantised like the 6008's 12-bit ADC (4.9 mV at +-10 V).
/// Faults for tests: unplug (every call fails) and a channel that does not exist.
#include <atomic>
#include <memory>

#include "semservo/hw/daq.hpp"
#include "semservo/hw/plants.hpp"

namespace semservo::hw {

/// Thread safety: calls may come from any thread; the plant is thread-safe.
class FakeDaq final : public Daq {
 public:
  explicit FakeDaq(std::shared_ptr<GripperPlant> plant, double amplifier_gain = 30.0);
  std::string name() const override { return "USB-6008 fake (Dev1)"; }
  core::Status open() override;
  void close() override { open_ = false; }
  bool is_open() const override { return open_; }
  core::Status write_analog_v(int ao_channel, double voltage_v) override;
  core::Result<double> read_analog_v(int ai_channel) override;
  AnalogRangeV ao_range_v() const override { return {0.0, 5.0}; }
  AnalogRangeV ai_range_v() const override { return {-10.0, 10.0}; }
  /// Simulates the USB cable being pulled.
  void set_unplugged(bool on) { unplugged_ = on; }

 private:
  std::shared_ptr<GripperPlant> plant_;
  double amplifier_gain_;
  std::atomic<bool> open_{false};
  std::atomic<bool> unplugged_{false};
};

}  // namespace semservo::hw
