// The simulator's signal model against the thesis and the SE physics it stands on: SNR versus
// magnification (thesis fig. 3.16), SE yield versus primary energy (universal yield curve), and
// line/frame averaging (noise / sqrt(N), drift accruing over the passes).
#include <catch2/catch.hpp>
#include <cmath>

#include "semservo/sim/specimen.hpp"
#include "semservo/sim/world.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simtest::acquire;
using simtest::quiet;

namespace {

double mean_snr(sim::World& w, int frames = 3) {
  double s = 0;
  for (int i = 0; i < frames; ++i) {
    acquire(w);
    s += w.truth().snr_db;
  }
  return s / frames;
}

// Mean SE signal (detector input, before offset and gain) of a noise-free 16-bit frame taken
// at contrast 0 (gain 0.08) and brightness 30 (offset 0.3), far from clipping.
double mean_signal(sim::World& w) {
  const double gain = 0.08;
  const cv::Mat img = simtest::to_float(acquire(w)) / 65535.0;
  double lo, hi;
  cv::minMaxLoc(img, &lo, &hi);
  CHECK(lo > 0.0);
  CHECK(hi < 1.0);
  return (cv::mean(img)[0] - 0.3) / gain + 0.5;
}

}  // namespace

TEST_CASE(
    "SNR falls with magnification at fixed dwell (thesis fig. 3.16), the default point keeps its "
    "SNR",
    "[unit][sim]") {
  SECTION("gold on carbon, 10k-30k x") {
    auto cfg = quiet("gold_on_carbon");
    cfg.seed = 1;
    sim::World w(cfg);
    const double at_default = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 10000));
    const double s10 = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 20000));
    const double s20 = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 30000));
    const double s30 = mean_snr(w);
    CAPTURE(at_default, s10, s20, s30);
    // The preset's operating point (10,000x, 15 kV, 360 ns) renders as before the model
    // (seed 1: 6.95 dB before clipping, the truth's definition then; 6.21 dB in the delivered
    // image, where the default contrast saturates about 12 % of the pixels).
    CHECK(at_default == Approx(6.21).margin(0.15));
    CHECK(s10 == Approx(at_default).margin(0.15));
    // Decreasing, by about a decibel over the range (fig. 3.16a: a nonuniform decrease).
    CHECK(s10 > s20);
    CHECK(s10 - s30 > 0.5);
    CHECK(s10 - s30 < 4.0);
  }
  SECTION("gold-on-silicon chessboard, 250-1000 x") {
    sim::World w(quiet("chessboard"));
    const double at_default = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 250));
    const double s250 = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 500));
    const double s500 = mean_snr(w);
    REQUIRE_FALSE(w.set_param("magnification", 1000));
    const double s1000 = mean_snr(w);
    CAPTURE(at_default, s250, s500, s1000);
    CHECK(s1000 == Approx(at_default).margin(0.15));
    CHECK(s250 > s500);
    CHECK(s500 > s1000);
    CHECK(s250 - s1000 > 1.5);
    CHECK(s250 - s1000 < 8.0);
  }
}

TEST_CASE("the contrast share follows the pixel size against the SE2 spread", "[unit][sim]") {
  // Pixel much larger than the spread: the pixel's own contrast; much smaller: 1 - f_se2.
  CHECK(sim::pixel_contrast_share(10.0, 0.1, 0.4) == Approx(1.0).margin(1e-3));
  CHECK(sim::pixel_contrast_share(0.001, 0.1, 0.4) == Approx(0.6).margin(1e-3));
  CHECK(sim::pixel_contrast_share(0.1, 0.1, 0.4) == Approx(0.8));
  // Kanaya-Okayama: about 1.5 um in silicon and 0.53 um in gold at 10 and 15 kV.
  CHECK(sim::kanaya_okayama_range_um(sim::Material::silicon, 10) == Approx(1.5).epsilon(0.05));
  CHECK(sim::kanaya_okayama_range_um(sim::Material::gold, 15) == Approx(0.53).epsilon(0.05));
}

TEST_CASE("SE yield follows the universal yield curve of each material", "[unit][sim]") {
  // The curve peaks at E_max with delta / delta_max = 1 and falls as E^-0.35 well above it.
  for (auto m :
       {sim::Material::carbon, sim::Material::silicon, sim::Material::gold, sim::Material::sio2}) {
    const double em = sim::se_yield_emax_kev(m);
    CAPTURE(em);
    CHECK(sim::se_yield_universal(em, em) == Approx(1.0).epsilon(0.01));
    CHECK(sim::se_yield_universal(0.8 * em, em) < sim::se_yield_universal(em, em));
    CHECK(sim::se_yield_universal(1.25 * em, em) < sim::se_yield_universal(em, em));
    CHECK(sim::se_yield_universal(30, em) / sim::se_yield_universal(15, em) ==
          Approx(std::pow(2.0, -0.35)).epsilon(0.005));
  }

  // In the rendered frames (noise off): the preset's voltage keeps its yields; the mean signal
  // falls as kV^-0.35 above a few kV and rises towards low kV.
  auto cfg = quiet("gold_on_carbon");
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  cfg.bit_depth = 16;
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("width", 256));
  REQUIRE_FALSE(w.set_param("height", 256));
  REQUIRE_FALSE(w.set_param("contrast", 0));
  REQUIRE_FALSE(w.set_param("brightness", 30));
  const double s15 = mean_signal(w);
  REQUIRE_FALSE(w.set_param("beam_kv", 30));
  const double s30 = mean_signal(w);
  REQUIRE_FALSE(w.set_param("beam_kv", 2));
  const double s2 = mean_signal(w);
  REQUIRE_FALSE(w.set_param("beam_kv", 15));
  const double s15b = mean_signal(w);
  CAPTURE(s15, s30, s2);
  CHECK(s15b == Approx(s15).epsilon(1e-4));
  CHECK(s30 / s15 == Approx(std::pow(2.0, -0.35)).epsilon(0.03));
  CHECK(s2 / s15 == Approx(2.0).epsilon(0.1));  // (2/15)^-0.35 = 2.02 for E >> E_max
  // Near E_max the curves part: gold (E_max 0.8 keV) saturates before carbon (0.3 keV), so at
  // 0.5 kV carbon has gained a third more than gold and the material contrast has changed.
  sim::Specimen sp(sim::SpecimenKind::gold_on_carbon, 1, 15);
  sp.set_beam_kv(0.5);
  CHECK(sp.yield_factor(sim::Material::carbon) > 1.3 * sp.yield_factor(sim::Material::gold));
  sp.set_beam_kv(15);
  CHECK(sp.yield_factor(sim::Material::gold) == 1.0f);
}

TEST_CASE("line and frame repeat average N passes: noise drops by sqrt(N)", "[unit][sim]") {
  auto noise_vs_truth = [](const char* param, int n) {
    auto make = [&](bool noise) {
      auto c = quiet("chessboard");
      c.bit_depth = 16;
      c.shot_noise = noise;
      if (!noise) c.detector_noise = 0;
      auto w = std::make_unique<sim::World>(c);
      REQUIRE_FALSE(w->set_param("width", 256));
      REQUIRE_FALSE(w->set_param("height", 256));
      REQUIRE_FALSE(w->set_param("brightness", 40));  // keep clear of clipping
      REQUIRE_FALSE(w->set_param(param, n));
      return w;
    };
    auto clean = make(false), noisy = make(true);
    const cv::Mat d = simtest::to_float(acquire(*noisy)) - simtest::to_float(acquire(*clean));
    cv::Scalar m, sd;
    cv::meanStdDev(d, m, sd);
    return sd[0];
  };
  for (const char* param : {"frame_repeat", "line_repeat"}) {
    const double s1 = noise_vs_truth(param, 1), s4 = noise_vs_truth(param, 4),
                 s16 = noise_vs_truth(param, 16);
    CAPTURE(param, s1, s4, s16);
    CHECK(s1 / s4 == Approx(2.0).epsilon(0.08));
    CHECK(s1 / s16 == Approx(4.0).epsilon(0.08));
  }
}

TEST_CASE("frame repeat: drift accrues over the passes", "[unit][sim]") {
  // Strong drift at 30,000x: 16 passes of 0.32 s each. The averaged frame shows the scene at
  // the mean of the pass times, i.e. shifted by about half the drift over the whole scan
  // against a single pass started at the same time.
  auto make = [](int repeat) {
    auto c = quiet("gold_on_carbon");
    c.drift = "strong";
    c.shot_noise = false;
    c.detector_noise = 0;
    auto w = std::make_unique<sim::World>(c);
    REQUIRE_FALSE(w->set_param("magnification", 30000));
    REQUIRE_FALSE(w->set_param("frame_repeat", repeat));
    return w;
  };
  auto one = make(1), avg = make(16);
  const auto d0 = avg->truth().drift_px;
  const cv::Mat a = acquire(*one), b = acquire(*avg);
  const auto d1 = avg->truth().drift_px;
  const cv::Point2d shift = simtest::shift_between(a, b);
  // Expected: the mean pass displacement relative to the first pass, about half the drift.
  const double ex = 0.5 * (d1[0] - d0[0]) * 15.0 / 16.0, ey = 0.5 * (d1[1] - d0[1]) * 15.0 / 16.0;
  CAPTURE(shift.x, shift.y, ex, ey, d1[0] - d0[0], d1[1] - d0[1]);
  REQUIRE(std::hypot(ex, ey) > 1.0);  // the drift is large enough to measure
  CHECK(std::hypot(shift.x - ex, shift.y - ey) < 0.25 * std::hypot(ex, ey) + 0.2);
}
