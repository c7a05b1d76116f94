#pragma once
// A scan controller that plays back frames it makes itself, one every `period`, numbered from
// 1: no SEM parameters (get answers 0, set accepts anything and changes nothing). For streaming
// set-ups that need a known picture, not a simulated SEM: the daemon tests and
// tools/experiments/large_frame_experiment.cpp.
#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <thread>
#include <utility>

#include "semservo/hw/scan_controller.hpp"

namespace semservo::experiments {

class PlaybackScanController : public hw::ScanController {
 public:
  PlaybackScanController(std::string name, std::chrono::milliseconds period)
      : name_(std::move(name)), period_(period) {}

  std::string name() const override { return name_; }
  core::Result<double> get(std::string_view) const override { return 0.0; }
  core::Status set(std::string_view, double) override { return {}; }
  std::uint64_t settings_generation() const override { return 0; }
  std::uint64_t next_sequence() const override { return seq_ + 1; }
  /// Waits one period, then hands out frame(sequence) numbered `sequence`.
  core::Result<core::FramePtr> acquire() final {
    std::this_thread::sleep_for(period_);
    const std::uint64_t sequence = ++seq_;
    auto f = frame(sequence);
    f->header.sequence = sequence;
    return core::FramePtr(std::move(f));
  }

 protected:
  /// The frame to hand out as number `sequence` (its header's sequence is set afterwards).
  virtual std::shared_ptr<core::Frame> frame(std::uint64_t sequence) = 0;

 private:
  std::string name_;
  std::chrono::milliseconds period_;
  std::atomic<std::uint64_t> seq_{0};  ///< read by next_sequence() while another thread scans
};

}  // namespace semservo::experiments
