#pragma once
/// The DAQ role of an external scan: analog outputs drive the SEM's X/Y deflection inputs and
/// analog inputs sample the detector video (SE, optionally BSE), both clocked from one
/// synchronised start and streamed in blocks. Implementations: comedi (Linux DAQ framework,
/// comedi_daq.hpp) and the simulator (sim/sim_daq.hpp), which samples the simulated World's
/// detector at the beam positions the outputs command.
#include <chrono>
#include <cstddef>
#include <span>
#include <string>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/hw/daq.hpp"

namespace semservo::hw {

/// What the device can do, read at open().
struct DaqCapabilities {
  std::string device;  ///< e.g. "comedi ni_pcimio on /dev/comedi0", "sim"
  int ao_channels = 0, ai_channels = 0;
  std::vector<AnalogRangeV> ao_ranges, ai_ranges;  ///< the device's ranges, in volts
  double min_ao_period_ns = 0;     ///< fastest AO sample period with the stream's AO channels
  double min_ai_period_ns = 0;     ///< fastest AI scan period (all the stream's AI channels)
  double period_quantum_ns = 1;    ///< periods are whole multiples of this (timer tick)
  std::size_t buffer_samples = 0;  ///< AO buffer the device preloads (samples, all channels)
};

/// One continuous stream: AO sample k (one value per AO channel, interleaved) is written at
/// k * ao_period_ns after the shared start; AI scans (one value per AI channel, interleaved)
/// run ai_per_ao times per AO sample, so AI scan i belongs to AO sample i / ai_per_ao.
struct DaqStreamConfig {
  std::vector<int> ao_channels{0, 1};  ///< x, y deflection
  std::vector<int> ai_channels{0};     ///< SE (then BSE, ...)
  AnalogRangeV ao_range{-10, 10};      ///< the range the outputs are programmed with
  AnalogRangeV ai_range{-10, 10};
  double ao_period_ns = 1000;
  int ai_per_ao = 1;           ///< oversampling: AI scans per AO sample
  std::size_t ao_samples = 0;  ///< length of the stream in AO samples (0: until stop())
};

/// Thread safety: write_ao and read_ai may run on two threads (writer and reader of one
/// stream); everything else from one owner thread.
class StreamingDaq {
 public:
  virtual ~StreamingDaq() = default;
  virtual std::string name() const = 0;
  /// Opens the device and reads its capabilities; the error names the device.
  virtual core::Status open() = 0;
  virtual void close() = 0;
  virtual bool is_open() const = 0;
  virtual DaqCapabilities capabilities() const = 0;
  /// Checks the stream against the device (channels, ranges, rates, period quantum) and returns
  /// the configuration the device will run (periods rounded to what it accepts). Refuses, with
  /// the limit named, what the device cannot do. Moves nothing.
  virtual core::Result<DaqStreamConfig> prepare(const DaqStreamConfig& want) = 0;
  /// Starts the prepared stream after preloading `preload_ao_v` (interleaved AO volts).
  virtual core::Status start(std::span<const float> preload_ao_v) = 0;
  /// Queues more AO samples (interleaved volts); waits up to `timeout` for buffer space.
  virtual core::Status write_ao(std::span<const float> ao_v, std::chrono::milliseconds timeout) = 0;
  /// Reads exactly out.size() AI values (interleaved per AI channel, volts), waiting up to
  /// `timeout`; a stuck device fails with timeout, never blocks for ever.
  virtual core::Status read_ai(std::span<float> out, std::chrono::milliseconds timeout) = 0;
  /// Cancels the stream (both directions). Always safe to call.
  virtual void stop() = 0;
  /// Holds the outputs at one point (the beam parks there between frames).
  virtual core::Status park(std::span<const float> ao_v) = 0;
};

}  // namespace semservo::hw
