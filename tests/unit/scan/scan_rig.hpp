#pragma once
// Test rig of the scan generator: the whole waveform of a plan, an ideal detector sampled at
// the commanded beam positions, and the reduction of its samples, block by block as a DAQ
// streams them.
#include <array>
#include <cmath>
#include <functional>
#include <vector>

#include "semservo/scan/scan_plan.hpp"

namespace semservo::scan::test {

/// A DAQ that plays any dwell, in 1 ns steps, in blocks of at most `block` samples.
inline DaqTiming fast_daq(std::size_t block = std::size_t{1} << 22) {
  DaqTiming d;
  d.min_ao_period_ns = 1, d.min_ai_period_ns = 1, d.period_quantum_ns = 1;
  d.max_block_samples = block;
  return d;
}

inline constexpr std::array<SafeRange, 2> kWide{SafeRange{-1e6, 1e6}, SafeRange{-1e6, 1e6}};

/// Every block of one frame pass, concatenated: x0 y0 x1 y1 ...
inline std::vector<float> frame_waveform(const ScanPlan& p) {
  std::vector<float> all;
  for (int b = 0; b < p.blocks(); ++b) {
    std::vector<float> xy(2 * p.block_ao_samples(b));
    p.waveform(b, xy);
    all.insert(all.end(), xy.begin(), xy.end());
  }
  return all;
}

/// The detector's value for AI sample `sub` (0..ai_per_ao-1) of an AO sample at field position
/// (u, v) in frame pass `pass`; `settle` is true for the samples the reducer must drop.
struct DetectorSample {
  double u, v;
  int pass, repeat, sub;  ///< frame pass, line repeat, AI sample within the pixel
  bool settle;
};
using Detector = std::function<float(const DetectorSample&)>;

/// Plays every block of every frame pass through `det` and reduces the samples.
inline cv::Mat scan_frame(const ScanPlan& p, const Detector& det, double ai_min_v,
                          double ai_max_v) {
  PixelReducer r(p, ai_min_v, ai_max_v);
  r.begin_frame();
  const int osr = p.ai_per_ao();
  const std::size_t line = p.line_samples();
  const std::size_t rep = static_cast<std::size_t>(p.settings().line_repeat);
  for (int pass = 0; pass < p.settings().frame_repeat; ++pass) {
    for (int b = 0; b < p.blocks(); ++b) {
      std::vector<float> xy(2 * p.block_ao_samples(b));
      p.waveform(b, xy);
      std::vector<float> ai;
      ai.reserve(xy.size() / 2 * static_cast<std::size_t>(osr));
      const std::size_t fs = b == 0 ? static_cast<std::size_t>(p.frame_settle_samples()) : 0;
      for (std::size_t k = 0; k < xy.size() / 2; ++k) {
        const auto f = p.volts_to_field(xy[2 * k], xy[2 * k + 1]);
        const bool settle =
            k < fs || (k - fs) % line < static_cast<std::size_t>(p.settle_samples());
        const int repeat = k < fs ? 0 : static_cast<int>((k - fs) / line % rep);
        for (int s = 0; s < osr; ++s) ai.push_back(det({f[0], f[1], pass, repeat, s, settle}));
      }
      r.accumulate(pass, b, ai);
    }
  }
  return r.finish();
}

/// The field fraction (-1..1) of pixel centre `i` on an axis of the scan area, before rotation.
inline double centre_fraction(int raster, int offset, int step, int i) {
  return 2.0 * (offset + (i + 0.5) * step) / raster - 1.0;
}

/// Where pixel (col, line) must be, in field fractions: the centre of its step x step cell on
/// the raster, rotated about the field centre in raster units, then shifted.
inline std::array<double, 2> expected_field(const ScanSettings& s, int col, int line) {
  constexpr double kDeg = 3.14159265358979323846 / 180.0;
  const ScanArea& a = s.area;
  const double rx = centre_fraction(a.width, a.x_offset, a.x_step, col) * a.width / 2;
  const double ry = centre_fraction(a.height, a.y_offset, a.y_step, line) * a.height / 2;
  const double c = std::cos(s.rotation_deg * kDeg), sn = std::sin(s.rotation_deg * kDeg);
  return {2 * (c * rx - sn * ry) / a.width + s.shift[0],
          2 * (sn * rx + c * ry) / a.height + s.shift[1]};
}

}  // namespace semservo::scan::test
