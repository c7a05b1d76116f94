#pragma once
/// The simulated DAQ of an external scan (hw::StreamingDaq on a sim::World): the AO volts drive
/// the simulated scan coils (a first-order lag), the beam lands where the instrument's true
/// field volts put it, and each AI scan samples the World's detector there (World::sample_beam)
/// through the detector's bandwidth (a first-order low-pass) and a 16-bit ADC. Limits like a
/// real board: AO and AI minimum periods, a period quantum, an AO buffer; docs/instruments.md,
/// "Simulated external scan and calibration".
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <vector>

#include "semservo/hw/streaming_daq.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {

struct SimDaqConfig {
  /// Scan-coil time constant (first-order lag of the beam behind the AO volts). 20 us: the
  /// external-scan inputs of SEM scan amplifiers settle in tens of microseconds (coil inductance
  /// over the amplifier's drive), which is why scan generators give each line a settle time.
  double coil_tau_ns = 20'000;
  /// The instrument's true deflection volts at the magnification in force: x = centre +- half
  /// spans the full field (the calibration measures these). Defaults = scan::FieldVolts{}, so
  /// the default calibration is right; a negative half flips the axis. +y is down the image.
  double centre_x_v = 0, centre_y_v = 0;
  double half_x_v = 4.85, half_y_v = 4.85;
  /// Detector and video amplifier bandwidth (first-order low-pass in time); 0 = unlimited.
  /// 4 MHz: an Everhart-Thornley chain's video bandwidth is a few MHz.
  double detector_bandwidth_hz = 4e6;
  /// The SEM's video output for black (level 0) and white (level 1), volts.
  double video_black_v = -10, video_white_v = 10;
  /// The board: one AI (the SE detector), two AO; ranges; fastest periods; timer tick; buffer.
  hw::AnalogRangeV ao_range{-10, 10}, ai_range{-10, 10};
  double min_ao_period_ns = 500, min_ai_period_ns = 500, period_quantum_ns = 10;
  std::size_t buffer_samples = std::size_t{1} << 20;  ///< AO buffer, samples of all channels
  int adc_bits = 16;
  /// Keeps the noise-free twin of every AI value read (take_clean_ai), for the true SNR.
  bool keep_clean = false;
  std::uint64_t seed = 1;  ///< noise draws

  /// Checks the values; the error names the field and what is allowed.
  core::Status validate() const;
};

/// Thread safety: as hw::StreamingDaq (write_ao and read_ai may run on two threads).
class SimDaq final : public hw::StreamingDaq {
 public:
  SimDaq(std::shared_ptr<World> world, SimDaqConfig cfg = {});
  ~SimDaq() override;

  std::string name() const override { return "sim"; }
  core::Status open() override;
  void close() override;
  bool is_open() const override;
  hw::DaqCapabilities capabilities() const override;
  core::Result<hw::DaqStreamConfig> prepare(const hw::DaqStreamConfig& want) override;
  core::Status start(std::span<const float> preload_ao_v) override;
  core::Status write_ao(std::span<const float> ao_v, std::chrono::milliseconds timeout) override;
  core::Status read_ai(std::span<float> out, std::chrono::milliseconds timeout) override;
  void stop() override;
  core::Status park(std::span<const float> ao_v) override;

  // --- simulator truth (tests and tools) ---
  /// The noise-free twin of the AI values read so far and not yet taken, in read order (only
  /// with keep_clean); returns how many were written to `out`.
  std::size_t take_clean_ai(std::span<float> out);
  /// Where the beam is now (field fractions, World::BeamPoint) and the coil target.
  World::BeamPoint beam() const;
  const SimDaqConfig& config() const { return cfg_; }

 private:
  /// Turns queued AO samples into AI values (lag, detector, bandwidth, ADC) into ai_ready_;
  /// called with mu_ held, renders with it released.
  core::Status generate(std::unique_lock<std::mutex>& lk);
  float to_adc_v(double level) const;

  std::shared_ptr<World> world_;
  SimDaqConfig cfg_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool open_ = false, prepared_ = false, running_ = false, stopped_ = false;
  hw::DaqStreamConfig stream_;
  std::deque<float> ao_queue_;  ///< interleaved AO volts not yet played
  std::deque<float> ai_ready_, clean_ready_, clean_taken_;
  std::uint64_t ao_played_ = 0, ai_read_ = 0, chunk_ = 0;
  std::int64_t t_start_ns_ = 0;
  double raster_width_ = 0;             ///< render pitch of the stream (from its waveform's steps)
  double beam_x_v_ = 0, beam_y_v_ = 0;  ///< coil state: where the beam is, in volts
  double target_x_v_ = 0, target_y_v_ = 0;
  std::int64_t beam_t_ns_ = 0;         ///< time of the coil state
  double lp_meas_ = 0, lp_clean_ = 0;  ///< detector low-pass state (video level)
  bool lp_init_ = false;
};

}  // namespace semservo::sim
