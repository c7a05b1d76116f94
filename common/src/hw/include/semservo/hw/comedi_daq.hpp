#pragma once
/// The external scan's DAQ on a comedi board (NI PCI-6251, PCIe-6361 class, as Odemis'
/// semcomedi drives them): AO x/y deflection and AI detector streams started together (AI by an
/// internal trigger, AO by the AI start), read()/write() on the comedi file with poll()
/// timeouts. The decisions that need no device live in comedi_plan.hpp and are unit-tested; this
/// class only reads the board into a ComediBoard and runs the plan's commands. comedilib's header
/// stays inside comedi_daq.cpp. Set-up and wiring: docs/instruments.md, "DAQ: comedi".
/// A stream runs until stop(), also after a finite one has delivered its samples: stop() it
/// before the next prepare().
#include <memory>
#include <string>

#include "semservo/hw/comedi_plan.hpp"
#include "semservo/hw/streaming_daq.hpp"

namespace semservo::hw {

class ComediDaq final : public StreamingDaq {
 public:
  explicit ComediDaq(std::string device_path);
  ~ComediDaq() override;
  ComediDaq(const ComediDaq&) = delete;
  ComediDaq& operator=(const ComediDaq&) = delete;

  std::string name() const override;
  core::Status open() override;
  void close() override;
  bool is_open() const override;
  DaqCapabilities capabilities() const override;
  core::Result<DaqStreamConfig> prepare(const DaqStreamConfig& want) override;
  core::Status start(std::span<const float> preload_ao_v) override;
  core::Status write_ao(std::span<const float> ao_v, std::chrono::milliseconds timeout) override;
  core::Status read_ai(std::span<float> out, std::chrono::milliseconds timeout) override;
  void stop() override;
  core::Status park(std::span<const float> ao_v) override;

  /// The board as read at open() (empty before).
  const ComediBoard& board() const;
  /// The prepared stream's plan (commands, ranges, buffers); nullptr before prepare().
  const ComediStreamPlan* plan() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// `--daq comedi:/dev/comedi0`: the DAQ on that comedi device file (not opened yet).
std::unique_ptr<StreamingDaq> make_comedi_daq(std::string device_path);

}  // namespace semservo::hw
