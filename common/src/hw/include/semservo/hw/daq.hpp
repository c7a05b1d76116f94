#pragma once
/// A data-acquisition device (NI USB-6008 class): a few analog outputs and inputs in volts.
#include <string>

#include "semservo/core/error.hpp"

namespace semservo::hw {

struct AnalogRangeV {
  double min_v = 0;
  double max_v = 0;
};

/// Thread safety: none; one owner uses a DAQ.
class Daq {
 public:
  virtual ~Daq() = default;
  virtual std::string name() const = 0;
  virtual core::Status open() = 0;
  virtual void close() = 0;
  virtual bool is_open() const = 0;
  virtual core::Status write_analog_v(int ao_channel, double voltage_v) = 0;
  virtual core::Result<double> read_analog_v(int ai_channel) = 0;
  virtual AnalogRangeV ao_range_v() const = 0;
  virtual AnalogRangeV ai_range_v() const = 0;
};

}  // namespace semservo::hw
