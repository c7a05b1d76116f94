#pragma once
/// The NI-DAQmx backend seam for a real USB-6008. NI's driver library is not available on this
/// platform, so this build's implementation reports `unimplemented` from open(). To add it:
/// link NIDAQmx, then in open() create one task per direction (DAQmxCreateTask), add
/// "<device>/ao<n>" with DAQmxCreateAOVoltageChan(..., 0.0, 5.0, DAQmx_Val_Volts, nullptr) and
/// "<device>/ai<n>" with DAQmxCreateAIVoltageChan(..., DAQmx_Val_Diff, -10.0, 10.0, ...);
/// write_analog_v -> DAQmxWriteAnalogScalarF64(task, true, timeout_s, v, nullptr);
/// read_analog_v -> DAQmxReadAnalogScalarF64(task, timeout_s, &v, nullptr); map every negative
/// DAQmx status to a core::Error with DAQmxGetExtendedErrorInfo's text and the device name.
#include <string>

#include "semservo/hw/daq.hpp"

namespace semservo::hw {

class NiDaqmxDaq final : public Daq {
 public:
  explicit NiDaqmxDaq(std::string device = "Dev1") : device_(std::move(device)) {}
  std::string name() const override { return "NI-DAQmx " + device_; }
  core::Status open() override;
  void close() override {}
  bool is_open() const override { return false; }
  core::Status write_analog_v(int ao_channel, double voltage_v) override;
  core::Result<double> read_analog_v(int ai_channel) override;
  AnalogRangeV ao_range_v() const override { return {0.0, 5.0}; }
  AnalogRangeV ai_range_v() const override { return {-10.0, 10.0}; }

 private:
  std::string device_;
};

}  // namespace semservo::hw
