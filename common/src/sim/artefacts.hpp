#pragma once
/// Internal to semservo::sim: the scan artefacts of one frame (sim::ScanArtefacts) drawn line
/// pass by line pass from the frame's noise seed, so a seed gives the same artefacts every run.
#include <cstdint>
#include <vector>

#include "semservo/sim/world.hpp"

namespace semservo::sim {

/// What one line pass gets: an offset added to the detector output, a relative gain that
/// multiplies signal and noise, and the line start's position error along x in frame pixels.
struct LineDraw {
  double offset = 0, gain = 1, jitter_px = 0;
};

/// The draws of every line pass of a frame, indexed as the scan timeline samples them:
/// line j's pass lp of frame pass fp at (fp * lines + j) * line_passes + lp.
class FrameArtefacts {
 public:
  FrameArtefacts(const ScanArtefacts& a, std::uint64_t noise_seed, int frame_passes, int lines,
                 int line_passes);
  const ScanArtefacts& config() const { return a_; }
  const LineDraw& at(int fp, int j, int lp) const {
    return draws_[static_cast<std::size_t>((fp * lines_ + j) * n_lp_ + lp)];
  }
  /// RMS of the jitter drawn for the frame's line passes (px).
  double jitter_rms_px() const;

 private:
  ScanArtefacts a_;
  int lines_, n_lp_;
  std::vector<LineDraw> draws_;
};

}  // namespace semservo::sim
