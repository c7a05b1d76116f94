#pragma once
/// A DAQ behind a serial line, in semservo's own line protocol: how the control server reaches a
/// DAQ it is not plugged into, such as the simulated SEM's FT-G32 wiring that the image server
/// hosts beside its fake NV 40/3 and MM3A (so `semservo run pick-and-place` closes the simulated
/// jaws), or a small bridge next to the microscope. No vendor device speaks it; it is ours:
///
///   request (ends in '\n')   reply (ends in '\n')
///   ID?                      <name of the DAQ>
///   RANGE?                   <ao min> <ao max> <ai min> <ai max>    (volts)
///   AO <channel> <volts>     OK | ERR <reason>
///   AI <channel>             <volts> | ERR <reason>
///
/// SerialDaq is the driver, FakeSerialDaq serves any Daq on a pseudo-terminal.
#include <chrono>
#include <memory>
#include <string>

#include "semservo/hw/daq.hpp"
#include "semservo/hw/pty_fake_device.hpp"
#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

/// Thread safety: none; one owner uses it (FtG32DaqGripper).
class SerialDaq final : public Daq {
 public:
  explicit SerialDaq(std::unique_ptr<SerialLine> line,
                     std::chrono::milliseconds reply_timeout = std::chrono::milliseconds(500));
  /// "DAQ bridge on /dev/pts/5 (USB-6008 fake (Dev1))" once open.
  std::string name() const override;
  /// Opens the line, asks ID? and RANGE?.
  core::Status open() override;
  void close() override;
  bool is_open() const override { return open_; }
  core::Status write_analog_v(int ao_channel, double voltage_v) override;
  core::Result<double> read_analog_v(int ai_channel) override;
  AnalogRangeV ao_range_v() const override { return ao_; }
  AnalogRangeV ai_range_v() const override { return ai_; }

 private:
  core::Result<std::string> query(const std::string& request);
  std::unique_ptr<SerialLine> line_;
  std::chrono::milliseconds timeout_;
  std::string id_;
  bool open_ = false;
  AnalogRangeV ao_{0, 5}, ai_{-10, 10};
};

/// Serves `daq` on a pseudo-terminal in the protocol above (opening it at start()).
/// Thread safety: as PtyFakeDevice; the Daq is only used on the fake's thread.
class FakeSerialDaq final : public PtyFakeDevice {
 public:
  explicit FakeSerialDaq(std::shared_ptr<Daq> daq);
  ~FakeSerialDaq() override;

 protected:
  std::optional<std::string> handle_request(const std::string& request) override;

 private:
  std::shared_ptr<Daq> daq_;
};

}  // namespace semservo::hw
