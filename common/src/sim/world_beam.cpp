// The detector of the simulated World sampled where an external scan puts the beam
// (World::sample_beam): the frame renderer (RasterSegments) read at arbitrary beam positions,
// and the detector's noise model (detector.cpp) applied per sample of the DAQ's duration.
#include <fmt/format.h>

#include <algorithm>
#include <cmath>

#include "raster_segment.hpp"
#include "render_job.hpp"
#include "semservo/sim/random.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {
namespace {

constexpr double kElectronC = 1.602176634e-19;
/// Scene displacement is sampled every this many samples and interpolated between.
constexpr std::size_t kStateStride = 64;

/// The job's raster over the bounding box of the beam positions (raster px of a
/// raster_width-wide grid over the field), no scan rotation nor beam shift of the World's own.
void fit_job_to_beam(RenderJob& job, std::span<const World::BeamPoint> pos, double raster_width,
                     double& u_org, double& v_org) {
  SemSettings& s = job.s;
  // Raster position i's centre sits at field fraction 2 (i + 0.5) / width - 1.
  auto to_raster = [&](float f) {
    return (static_cast<double>(f) + 1.0) * 0.5 * raster_width - 0.5;
  };
  double u0 = 1e300, u1 = -1e300, v0 = 1e300, v1 = -1e300;
  for (const auto& p : pos) {
    const double u = to_raster(p.x), v = to_raster(p.y);
    u0 = std::min(u0, u), u1 = std::max(u1, u), v0 = std::min(v0, v), v1 = std::max(v1, v);
  }
  s.width = s.height = raster_width;
  s.scan_x = std::floor(u0) - 1, s.scan_y = std::floor(v0) - 1;
  s.scan_w = std::ceil(u1) - s.scan_x + 2, s.scan_h = std::ceil(v1) - s.scan_y + 2;
  s.scan_step = 1;
  // The waveform carries rotation and shift; the lens rotation stays (it is the column's).
  job.o.rotation_deg -= s.scan_rotation_deg;
  s.scan_rotation_deg = 0;
  s.beam_shift_x_um = s.beam_shift_y_um = 0;
  job.o.pixel_um = job.o.render_um = s.raster_um();
  u_org = s.scan_x, v_org = s.scan_y;
}

LineState lerp(const LineState& a, const LineState& b, double f) {
  LineState l;
  l.spec_x_um = a.spec_x_um + f * (b.spec_x_um - a.spec_x_um);
  l.spec_y_um = a.spec_y_um + f * (b.spec_y_um - a.spec_y_um);
  l.grip_x_um = a.grip_x_um + f * (b.grip_x_um - a.grip_x_um);
  l.grip_y_um = a.grip_y_um + f * (b.grip_y_um - a.grip_y_um);
  return l;
}

}  // namespace

core::Status World::sample_beam(std::span<const BeamPoint> pos, std::int64_t t0_ns, double dt_ns,
                                double raster_width, std::uint64_t noise_seed,
                                std::span<float> measured, std::span<float> clean) const {
  using core::Errc;
  if (measured.size() != pos.size() || clean.size() != pos.size())
    return {Errc::invalid_argument,
            fmt::format("sim: sample_beam: {} positions but {} measured and {} clean values",
                        pos.size(), measured.size(), clean.size())};
  if (!(dt_ns > 0) || !std::isfinite(dt_ns))
    return {Errc::invalid_argument, fmt::format("sim: sample_beam: dt_ns {} is not > 0", dt_ns)};
  if (!(raster_width >= 2 && raster_width <= 65536))
    return {Errc::invalid_argument,
            fmt::format("sim: sample_beam: raster_width {} is not in 2..65536", raster_width)};
  if (pos.empty()) return {};
  for (const auto& p : pos)
    if (!std::isfinite(p.x) || !std::isfinite(p.y) || std::abs(p.x) > 8 || std::abs(p.y) > 8)
      return {Errc::out_of_range,
              fmt::format("sim: sample_beam: beam position ({}, {}) field fractions is outside "
                          "-8..8",
                          p.x, p.y)};
  RenderJob job = beam_job(t0_ns);
  double u_org = 0, v_org = 0;
  fit_job_to_beam(job, pos, raster_width, u_org, v_org);
  // The scene's displacement at knots every kStateStride samples (and the last).
  const std::size_t n = pos.size();
  std::vector<LineState> knots;
  for (std::size_t i = 0; i < n + kStateStride; i += kStateStride) {
    const double t =
        static_cast<double>(t0_ns) + (static_cast<double>(std::min(i, n)) + 0.5) * dt_ns;
    knots.push_back(beam_line_state(static_cast<std::int64_t>(t)));
  }
  RasterSegments segments;
  segments.begin_frame(job);
  segments.set_motion_margin(&knots);
  // The detector (detector.cpp): electrons per unit signal in dt, detector noise of that
  // bandwidth, then the amplifier's gain and offset (contrast, brightness).
  const double n_ref = job.eff * job.s.probe_current_pa * 1e-12 * dt_ns * 1e-9 / kElectronC;
  const double det_sigma = job.det_noise * std::sqrt(1000.0 / dt_ns);
  const double gain = 0.8 * std::pow(10.0, (job.contrast - 50) / 50.0);
  const double offset = 0.5 + (job.brightness - 50) / 100.0 - 0.5 * gain;
  const bool shot = job.shot_noise && n_ref > 0;
  const FastNormal& normal = FastNormal::instance();
  const SmallPoisson& poisson = SmallPoisson::instance();
  Rng rng(mix64(cfg_.seed, 0xBEA3ull, noise_seed));
  for (std::size_t i = 0; i < n; ++i) {
    const std::size_t k = i / kStateStride;
    const double f = static_cast<double>(i % kStateStride) / kStateStride;
    const LineState L = lerp(knots[k], knots[k + 1], f);
    const double u = (static_cast<double>(pos[i].x) + 1.0) * 0.5 * raster_width - 0.5 - u_org;
    const double v = (static_cast<double>(pos[i].y) + 1.0) * 0.5 * raster_width - 0.5 - v_org;
    const double sig = std::max(0.0, segments.sample_point(L, u, v) * job.gain_current);
    double meas = sig;
    const std::uint64_t bits = rng.next();
    if (shot) {
      const double lam = sig * n_ref;
      const double cnt =
          lam >= SmallPoisson::kMaxMean
              ? std::max(0.0, lam + std::sqrt(lam) * normal(static_cast<std::uint32_t>(bits)))
              : static_cast<double>(poisson(static_cast<float>(lam), rng.next()));
      meas = cnt / n_ref;
    }
    meas += det_sigma * normal(static_cast<std::uint32_t>(bits >> 32));
    clean[i] = static_cast<float>(offset + gain * sig);
    measured[i] = static_cast<float>(offset + gain * meas);
  }
  return {};
}

}  // namespace semservo::sim
