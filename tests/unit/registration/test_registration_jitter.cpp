// Drift registration under scan-line jitter (issue O, item 3): phase correlation's translation
// error from jitter is a weighted mean of the lines' shifts, sigma_j sqrt(2 / H_eff) in x and
// second order in y (tools/experiments/jitter_rig.hpp, docs/results/drift.md "Under scan-line
// jitter"). Checked first on known line shifts of simulator frames (the prediction itself), then
// on the simulator's own jitter against its true drift (the error stays within the white-noise
// error plus the predicted share).
#include <catch2/catch.hpp>

#include <cmath>
#include <random>
#include <vector>

#include "drift_rig.hpp"
#include "jitter_rig.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/registration.hpp"

using namespace semservo;
using experiments::DriftRig;

namespace {

struct Frames {
  cv::Mat clean, noise_a, noise_b;  // clean field; two independent noise fields of the sim
};

/// A clean frame of the drift field and two noise realisations of the simulator (noisy frame
/// minus its noise-free twin, same seed and drift).
Frames sim_frames(int size) {
  auto make = [size](bool noise) {
    DriftRig rig(10000, 11, [noise](sim::WorldConfig& c) {
      if (!noise) {
        c.shot_noise = false;
        c.detector_noise = 0;
      }
    });
    rig.set("width", size);
    rig.set("height", size);
    return rig;
  };
  DriftRig noisy = make(true), clean = make(false);
  Frames f;
  cv::Mat n0 = noisy.acquire().first, c0 = clean.acquire().first;
  noisy.world->advance_time_s(30);
  clean.world->advance_time_s(30);
  cv::Mat n1 = noisy.acquire().first, c1 = clean.acquire().first;
  c0.convertTo(f.clean, CV_32F);
  cv::Mat a, b, c1f;
  n0.convertTo(a, CV_32F);
  n1.convertTo(b, CV_32F);
  c1.convertTo(c1f, CV_32F);
  f.noise_a = a - f.clean;
  f.noise_b = b - c1f;
  return f;
}

}  // namespace

TEST_CASE("predicted jitter share matches phase correlation on known line shifts", "[unit][sim]") {
  const int size = GENERATE(512, 256);
  const double sigma = 0.3;
  const Frames fr = sim_frames(size);
  const cv::Mat ref0 = fr.clean + fr.noise_a, cur0 = fr.clean + fr.noise_b;
  vision::PhaseCorrelator pc;
  const auto pred = experiments::predicted_jitter_share(fr.clean, ref0, cur0, sigma, pc.options());
  const auto white = pc.estimate(ref0, cur0);
  REQUIRE(white.ok);
  std::mt19937 rng(5);
  std::normal_distribution<double> z(0, sigma);
  const int trials = 40;
  double sx = 0, sy = 0;
  for (int t = 0; t < trials; ++t) {
    std::vector<double> j1(static_cast<size_t>(size)), j2(static_cast<size_t>(size));
    for (auto* j : {&j1, &j2})
      for (double& v : *j) v = z(rng);
    const cv::Mat ref = experiments::shift_lines(fr.clean, j1) + fr.noise_a;
    const cv::Mat cur = experiments::shift_lines(fr.clean, j2) + fr.noise_b;
    const auto r = pc.estimate(ref, cur);
    REQUIRE(r.ok);
    // The same noise with and without the shifts: the difference is the jitter's own part.
    sx += std::pow(r.dx_px - white.dx_px, 2);
    sy += std::pow(r.dy_px - white.dy_px, 2);
  }
  const double mx = std::sqrt(sx / trials), my = std::sqrt(sy / trials);
  INFO(size << " lines: measured x " << mx << " y " << my << " px; predicted x " << pred.x_px
            << " y " << pred.y_px << " px, H_eff " << pred.lines_eff);
  // 40 trials measure an RMS to about 11 % (1 sd); 0.75..1.33 is about 2.5 sd either way.
  CHECK(mx >= 0.75 * pred.x_px);
  CHECK(mx <= 1.33 * pred.x_px);
  // Rows weighted by their gradient energy and the taper: fewer effective lines than lines.
  CHECK(pred.lines_eff < size);
  CHECK(pred.lines_eff > 0.3 * size);
  // y only through the lines' x/y gradient cross terms: far below x.
  CHECK(my < 0.5 * mx);
  CHECK(pred.y_px < 0.5 * pred.x_px);
}
