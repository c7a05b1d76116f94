#include "artefacts.hpp"

#include <cmath>

#include "semservo/sim/random.hpp"

namespace semservo::sim {
namespace {
constexpr std::uint64_t kArtefactStream = 0xA27EFAC7ull;
}  // namespace

FrameArtefacts::FrameArtefacts(const ScanArtefacts& a, std::uint64_t noise_seed, int frame_passes,
                               int lines, int line_passes)
    : a_(a), lines_(lines), n_lp_(line_passes) {
  draws_.resize(static_cast<std::size_t>(frame_passes) * static_cast<std::size_t>(lines) *
                static_cast<std::size_t>(line_passes));
  // One stream for the frame, independent of the pixel noise (which hashes the line index).
  Rng rng(mix64(noise_seed, kArtefactStream));
  for (LineDraw& d : draws_) {
    // Always three deviates per pass: turning one artefact on leaves the others' draws alone.
    const double zo = rng.normal(), zg = rng.normal(), zj = rng.normal();
    d.offset = a.line_offset_sd * zo;
    d.gain = 1.0 + a.line_gain_sd * zg;
    d.jitter_px = a.jitter_px_rms * zj;
  }
}

double FrameArtefacts::jitter_rms_px() const {
  if (draws_.empty()) return 0;
  double s = 0;
  for (const LineDraw& d : draws_) s += d.jitter_px * d.jitter_px;
  return std::sqrt(s / static_cast<double>(draws_.size()));
}

}  // namespace semservo::sim
