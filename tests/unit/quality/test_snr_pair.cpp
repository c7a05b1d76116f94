// Two-frame SNR (Frank and Al-Ali) against truth: the simulator's per-frame SNR of two
// consecutive frames, and synthetic pairs with a known shift and known noise.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <memory>
#include <random>
#include <stdexcept>
#include <vector>

#include "../registration/synthetic_sem.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo/vision/snr_pair.hpp"
#include "synthetic.hpp"

using namespace semservo;

namespace {

/// An operating point of the simulated SEM: dwell, probe current, detector noise and contrast
/// (lower contrast at low SNR keeps the noise inside the grey scale).
struct OperatingPoint {
  double dwell_ns, probe_current_pa, detector_noise, contrast;
};

/// Two consecutive frames of the same field and their truth.
struct SimPair {
  cv::Mat a, b;
  double truth_a_db = 0, truth_b_db = 0;
  double clipped = 0;
  cv::Point2d drift_px;  ///< true displacement of B's content relative to A's
};

/// `shift_px`: a beam shift between the frames (the field moves by it), on top of drift.
SimPair sim_pair(const OperatingPoint& p, int bits, std::uint64_t seed, const char* drift,
                 cv::Point2d shift_px, double mag = 25000, bool noise = true) {
  sim::WorldConfig c;
  c.specimen = "gold_on_carbon";
  c.seed = seed;
  c.drift = drift;
  c.bit_depth = bits;
  c.detector_noise = noise ? p.detector_noise : 0.0;
  c.shot_noise = noise;
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("width", 384));
  REQUIRE_FALSE(w.set_param("height", 384));
  REQUIRE_FALSE(w.set_param("magnification", mag));
  REQUIRE_FALSE(w.set_param("brightness", 35));
  REQUIRE_FALSE(w.set_param("contrast", p.contrast));
  REQUIRE_FALSE(w.set_param("focus_step", std::round(w.truth().best_focus_step)));
  REQUIRE_FALSE(w.set_param("dwell_ns", p.dwell_ns));
  REQUIRE_FALSE(w.set_param("probe_current_pa", p.probe_current_pa));
  SimPair s;
  auto fa = w.acquire();
  REQUIRE(fa.ok());
  s.a = (*fa)->image;
  s.truth_a_db = w.truth().snr_db;
  const auto d0 = w.truth().drift_px;
  if (shift_px != cv::Point2d()) {
    const double um_per_px = w.truth().pixel_size_nm * 1e-3;
    // The beam moves right: the content moves left on the screen.
    REQUIRE_FALSE(w.set_param("beam_shift_x_um", -shift_px.x * um_per_px));
    REQUIRE_FALSE(w.set_param("beam_shift_y_um", -shift_px.y * um_per_px));
  }
  auto fb = w.acquire();
  REQUIRE(fb.ok());
  s.b = (*fb)->image;
  s.truth_b_db = w.truth().snr_db;
  const auto d1 = w.truth().drift_px;
  s.drift_px = {d1[0] - d0[0], d1[1] - d0[1]};
  s.clipped =
      std::max(vision::clipped_fraction(s.a).total(), vision::clipped_fraction(s.b).total());
  return s;
}

const std::vector<OperatingPoint>& operating_points() {
  static const std::vector<OperatingPoint> kPoints = {
      {50, 100, 0.1, 20},   {100, 100, 0.1, 25},  {200, 100, 0.1, 30},   {500, 100, 0.1, 30},
      {1000, 100, 0.1, 30}, {3000, 100, 0.1, 30}, {10000, 100, 0.1, 30}, {3000, 100, 0.02, 30},
  };
  return kPoints;
}

/// One operating point's measurements: truth, still pair, moved pair, its noise-free twin.
struct PointResult {
  double truth_db = 0;  ///< mean of the still frames' truth
  double still_db = 0;  ///< pair estimate, no motion between the frames
  double moved_truth_db = 0;
  double moved_db = 0;       ///< pair estimate, sub-pixel beam shift plus drift between the frames
  double twin_mismatch = 0;  ///< 1 - rho of the moved pair's noise-free twin (rendering residual)
  double twin_db = 0;        ///< the moved truth with the twin's residual counted as noise
  double single_db = 0;      ///< default single-image estimate, mean of the still frames
  cv::Point2d shift_px;
};

PointResult measure_point(const OperatingPoint& p, int bits, std::uint64_t seed) {
  const cv::Point2d beam_shift(2.37, -1.62);
  const SimPair still = sim_pair(p, bits, seed, "none", {});
  const SimPair moved = sim_pair(p, bits, seed, "thesis", beam_shift);
  const SimPair twin = sim_pair(p, bits, seed, "thesis", beam_shift, 25000, false);
  const auto es = vision::estimate_snr_pair(still.a, still.b);
  const auto em = vision::estimate_snr_pair(moved.a, moved.b);
  REQUIRE(es.ok);
  REQUIRE(em.ok);
  const auto et = vision::snr_of_shifted_pair(twin.a, twin.b, {em.dx_px, em.dy_px});
  PointResult r;
  r.truth_db = 0.5 * (still.truth_a_db + still.truth_b_db);
  r.still_db = es.snr_db;
  r.moved_truth_db = 0.5 * (moved.truth_a_db + moved.truth_b_db);
  r.moved_db = em.snr_db;
  r.twin_mismatch = 1 - et.rho;
  // The twin's residual adds twin_mismatch x signal variance to the noise the pair sees.
  r.twin_db = -10 * std::log10(std::pow(10.0, -r.moved_truth_db / 10) + r.twin_mismatch);
  r.single_db = 0.5 * (vision::estimate_snr(still.a).snr_db + vision::estimate_snr(still.b).snr_db);
  r.shift_px = {em.dx_px, em.dy_px};
  return r;
}

}  // namespace

// The table of docs/results/quality.md ("Two-frame SNR"); not a check.
TEST_CASE("two-frame SNR measurement on the simulator", "[.][measure][snr_pair]") {
  std::printf(
      "bits seed dwell_ns det_noise truth still moved_truth moved twin twin_mismatch "
      "single dx dy\n");
  for (int bits : {8, 16}) {
    for (std::uint64_t seed : {7, 8, 9}) {
      for (const auto& p : operating_points()) {
        const PointResult r = measure_point(p, bits, seed);
        std::printf("%d %d %.0f %.2f %.2f %.2f %.2f %.2f %.2f %.5f %.2f %.3f %.3f\n", bits,
                    int(seed), p.dwell_ns, p.detector_noise, r.truth_db, r.still_db,
                    r.moved_truth_db, r.moved_db, r.twin_db, r.twin_mismatch, r.single_db,
                    r.shift_px.x, r.shift_px.y);
      }
    }
  }
}

// Tolerances from the measurement above (3 seeds x 8 points x 8/16 bit, -6.8..19.6 dB truth):
// still pairs within 0.09 dB of truth; moved pairs within 0.32 dB, 0.15 dB once the
// simulator's rendering residual of a sub-pixel shift (its noise-free twin's 1 - rho,
// 0.0006-0.002) is counted; the single-image estimate within 0.11 dB of the still pair.
TEST_CASE("two-frame SNR matches the simulator's truth at -5..20 dB, with and without drift",
          "[unit][snr][snr_pair][sim]") {
  struct Run {
    int bits;
    std::uint64_t seed;
  };
  double lo = 1e9, hi = -1e9, sum_single = 0;
  int n = 0;
  for (const Run run : {Run{8, 7}, Run{8, 8}, Run{16, 9}}) {
    for (const auto& p : operating_points()) {
      const PointResult r = measure_point(p, run.bits, run.seed);
      INFO(run.bits << "-bit, seed " << run.seed << ", " << p.dwell_ns << " ns, detector noise "
                    << p.detector_noise << ": truth " << r.truth_db << " dB, still pair "
                    << r.still_db << ", moved pair " << r.moved_db << " (truth " << r.moved_truth_db
                    << ", with the twin's residual " << r.twin_db << "), single-image "
                    << r.single_db);
      CHECK(std::abs(r.still_db - r.truth_db) <= 0.15);
      CHECK(std::abs(r.moved_db - r.moved_truth_db) <= 0.35);
      CHECK(std::abs(r.moved_db - r.twin_db) <= 0.2);
      CHECK(std::abs(r.single_db - r.still_db) <= 0.2);
      // The registered shift is the beam shift (rotated by the scan geometry) plus drift.
      CHECK(r.shift_px.x == Approx(2.3).margin(0.2));
      CHECK(r.shift_px.y == Approx(-1.55).margin(0.2));
      lo = std::min(lo, r.truth_db);
      hi = std::max(hi, r.truth_db);
      sum_single += r.single_db - r.still_db;
      ++n;
    }
  }
  CHECK(lo < -5);  // the range the issue asks for is covered
  CHECK(hi > 19);
  CHECK(std::abs(sum_single / n) <= 0.08);  // no bias of the single-image estimate
}

TEST_CASE("two-frame SNR of a synthetic pair with a known sub-pixel shift",
          "[unit][snr][snr_pair]") {
  const cv::Mat render = semservo::testing::render_gold_on_carbon(512 + 64, 3);
  const cv::Mat a0 = semservo::testing::crop_centre(render, 512);
  const double sd0 = semservo::test::std_of(a0);
  // 16-bit frames, signal std 1000 grey levels about mid-scale: nothing clips even at -5 dB.
  auto frame = [&](const cv::Mat& clean, double noise_std, std::uint64_t seed) {
    cv::Mat1f n(clean.size());
    cv::RNG(seed).fill(n, cv::RNG::NORMAL, 0, noise_std);
    cv::Mat out;
    cv::Mat1f(clean * (1000 / sd0) + 20000 + n).convertTo(out, CV_16U);
    return out;
  };
  for (const cv::Point2d d :
       {cv::Point2d(0, 0), cv::Point2d(2.37, -1.62), cv::Point2d(-5.5, 3.5)}) {
    const cv::Mat b0 =
        semservo::testing::crop_centre(semservo::testing::fourier_shift(render, d.x, d.y), 512);
    for (double snr_db : {-5.0, 0.0, 10.0, 20.0}) {
      const double sigma = 1000 / std::pow(10.0, snr_db / 20);
      const cv::Mat a = frame(a0, sigma, 11), b = frame(b0, sigma, 12);
      const auto e = vision::estimate_snr_pair(a, b);
      INFO("shift " << d << ", " << snr_db << " dB: got " << e.snr_db << " dB, shift (" << e.dx_px
                    << ", " << e.dy_px << ") " << e.reason);
      REQUIRE(e.ok);
      // Registration and sampling errors (rho's sd is (1 - rho^2) / sqrt(N), 0.045 dB at -5 dB
      // on 2.4e5 px): three standard deviations.
      const double margin_px = snr_db < 0 ? 0.12 : snr_db == 0 ? 0.06 : 0.02;
      const double margin_db = snr_db <= 0 ? 0.15 : 0.05;
      CHECK(e.dx_px == Approx(d.x).margin(margin_px));
      CHECK(e.dy_px == Approx(d.y).margin(margin_px));
      // Truth over the overlap the estimate used: the noise added, the clean crop's variance.
      cv::Mat1f clean, noise;
      a.convertTo(noise, CV_32F);
      clean = cv::Mat1f(a0 * (1000 / sd0) + 20000);
      noise -= clean;
      const double n_sd = semservo::test::std_of(noise(e.overlap));
      const double s_sd = semservo::test::std_of(clean(e.overlap));
      CHECK(e.snr_db == Approx(20 * std::log10(s_sd / n_sd)).margin(margin_db));
      CHECK(e.noise_std == Approx(n_sd).epsilon(0.01));
      CHECK(e.signal_std == Approx(s_sd).epsilon(0.01));
      CHECK(e.rho == Approx(s_sd * s_sd / (s_sd * s_sd + n_sd * n_sd)).margin(0.006));
      CHECK(e.overlap.width == 512 - int(std::abs(std::lround(e.dx_px))) - 16);
      CHECK(e.overlap.height == 512 - int(std::abs(std::lround(e.dy_px))) - 16);
      CHECK(e.overlap_fraction == Approx(double(e.overlap.area()) / (512.0 * 512.0)));
    }
  }
}

TEST_CASE("two-frame SNR of smooth periodic structure falls back to whitened registration",
          "[unit][snr][snr_pair]") {
  // A broad, periodic pattern: the plain cross-correlation peak is too flat to be significant.
  auto pattern = [](double x, double y) {
    return 100 + 40 * std::sin(x * 0.21) * std::cos(y * 0.17) + 30 * std::sin((x + y) * 0.07);
  };
  cv::Mat1f a0(128, 128), b0(128, 128);
  for (int y = 0; y < 128; ++y) {
    for (int x = 0; x < 128; ++x) {
      a0(y, x) = float(pattern(x, y));
      b0(y, x) = float(pattern(x - 1.3, y + 0.6));
    }
  }
  const cv::Mat a = semservo::test::add_noise(a0, 8, 1, CV_8U);
  const cv::Mat b = semservo::test::add_noise(b0, 8, 2, CV_8U);
  vision::SnrPairOptions no_fallback;
  no_fallback.fallback_whitening_alpha = -1;
  const auto refused = vision::estimate_snr_pair(a, b, no_fallback);
  CHECK_FALSE(refused.ok);
  CHECK_THAT(refused.reason, Catch::Contains("no significant correlation peak"));
  const auto e = vision::estimate_snr_pair(a, b);
  REQUIRE(e.ok);
  cv::Mat1f noise;
  a.convertTo(noise, CV_32F);
  noise -= a0;
  const double truth_db = 20 * std::log10(semservo::test::std_of(a0(e.overlap)) /
                                          semservo::test::std_of(noise(e.overlap)));
  INFO("truth " << truth_db << " dB, got " << e.snr_db << " dB at (" << e.dx_px << ", " << e.dy_px
                << ") px");
  CHECK(e.snr_db == Approx(truth_db).margin(0.2));  // measured 0.12 dB low, the shift 0.3 px off
}

TEST_CASE("the all-pass shift keeps white noise's variance, an interpolating warp does not",
          "[unit][snr][snr_pair]") {
  cv::Mat1f n(512, 512);
  cv::RNG(3).fill(n, cv::RNG::NORMAL, 0, 10);
  const cv::Rect inner(16, 16, 480, 480);
  const double v0 = std::pow(semservo::test::std_of(n(inner)), 2);
  for (double f : {0.25, 0.5}) {
    const cv::Mat s = vision::fractional_shift(n, f, -f);
    REQUIRE(s.type() == CV_64F);
    // Only the Nyquist row and column lose power (1 - cos^2(pi f) of 2/512 of the variance).
    CHECK(std::pow(semservo::test::std_of(s(inner)), 2) / v0 == Approx(1).margin(0.006));
    cv::Mat linear;
    const cv::Matx23f m(1, 0, f, 0, 1, -f);
    cv::warpAffine(n, linear, m, n.size(), cv::INTER_LINEAR | cv::WARP_INVERSE_MAP);
    // Bilinear weights (1 - f, f) per axis keep ((1 - f)^2 + f^2)^2 of it: 39 % at 0.25 px.
    CHECK(std::pow(semservo::test::std_of(linear(inner)), 2) / v0 ==
          Approx(std::pow((1 - f) * (1 - f) + f * f, 2)).margin(0.01));
  }
  // The direction: out(x, y) = in(x + fx, y + fy).
  cv::Mat1f ramp(64, 64);
  for (int y = 0; y < 64; ++y)
    for (int x = 0; x < 64; ++x) ramp(y, x) = float(std::sin(0.2 * x) + std::cos(0.15 * y));
  const cv::Mat s = vision::fractional_shift(ramp, 0.3, -0.2);
  CHECK(s.at<double>(32, 32) == Approx(std::sin(0.2 * 32.3) + std::cos(0.15 * 31.8)).margin(1e-3));
  CHECK_THROWS_WITH(vision::fractional_shift(ramp, 0.7, 0), Catch::Contains("not within +-0.5"));
}

TEST_CASE("two-frame SNR refuses bad pairs with a clear error", "[unit][snr][snr_pair]") {
  const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.5, 4);
  const cv::Mat a = semservo::test::add_noise(clean, 5, 1, CV_8U);
  const cv::Mat b = semservo::test::add_noise(clean, 5, 2, CV_8U);
  REQUIRE(vision::estimate_snr_pair(a, b).ok);

  CHECK_THROWS_WITH(vision::estimate_snr_pair(a, b(cv::Rect(0, 0, 200, 256))),
                    Catch::Contains("A is 256x256 px, B is 200x256 px"));
  CHECK_THROWS_WITH(vision::estimate_snr_pair(cv::Mat(), b),
                    Catch::Contains("A is an empty image"));
  CHECK_THROWS_WITH(vision::estimate_snr_pair(a, cv::Mat()),
                    Catch::Contains("B is an empty image"));
  cv::Mat b16, af;
  b.convertTo(b16, CV_16U, 257);
  a.convertTo(af, CV_32F);
  CHECK_THROWS_WITH(vision::estimate_snr_pair(a, b16), Catch::Contains("A is 8-bit, B is 16-bit"));
  CHECK_THROWS_WITH(vision::estimate_snr_pair(af, b),
                    Catch::Contains("only single-channel 8- or 16-bit"));
  CHECK_THROWS_WITH(vision::estimate_snr_pair(a(cv::Rect(0, 0, 16, 16)), b(cv::Rect(0, 0, 16, 16))),
                    Catch::Contains("too small"));

  // Two frames of noise alone: nothing to register on.
  cv::Mat n1(256, 256, CV_8U), n2(256, 256, CV_8U);
  cv::randn(n1, 128, 30);
  cv::randn(n2, 128, 30);
  const auto noise = vision::estimate_snr_pair(n1, n2);
  CHECK_FALSE(noise.ok);
  CHECK_THAT(noise.reason, Catch::Contains("B does not register onto A"));
  CHECK(noise.snr_db == 0);

  // A shift that leaves too little of the frame.
  const auto far = vision::snr_of_shifted_pair(a, b, {180, 10});
  CHECK_FALSE(far.ok);
  CHECK_THAT(far.reason, Catch::Contains("overlap too little: a shift of (180.00, 10.00) px"));

  // A rotated pair, with the rotation guard on: refused, not registered by log-polar.
  const cv::Mat big = semservo::testing::render_gold_on_carbon(320, 5);
  std::mt19937 rng(3);
  const cv::Mat r0 =
      semservo::testing::degrade(semservo::testing::crop_centre(big, 256), 15, 1, 1, rng);
  const cv::Mat r1 = semservo::testing::degrade(
      semservo::testing::rotate_translate_crop(big, 256, 1.0, 1.5, 0.5, nullptr), 15, 1, 1, rng);
  vision::SnrPairOptions guarded;
  guarded.rotation_guard.enabled = true;
  const auto rotated = vision::estimate_snr_pair(r0, r1, guarded);
  CHECK_FALSE(rotated.ok);
  CHECK_THAT(rotated.reason, Catch::Contains("B does not register onto A (rotation"));

  // Constant frames: finite numbers, no NaN.
  const cv::Mat k1(64, 64, CV_16U, cv::Scalar(1000)), k2(64, 64, CV_16U, cv::Scalar(1003));
  const auto flat = vision::snr_of_shifted_pair(k1, k2, {0.4, 0});
  REQUIRE(flat.ok);
  CHECK(flat.rho == 0);
  CHECK(flat.snr_db == vision::kSnrFloorDb);
  CHECK(std::isfinite(flat.noise_std));
  CHECK(flat.signal_std == 0);
  CHECK_FALSE(vision::estimate_snr_pair(k1, k1).ok);  // nothing to register on either
  // Identical noise-free frames: no noise, the cap.
  const cv::Mat c8 = semservo::test::add_noise(clean, 0, 1, CV_8U);
  const auto same = vision::snr_of_shifted_pair(c8, c8, {0, 0});
  CHECK(same.snr_db == vision::kSnrCapDb);
  CHECK(same.noise_std == 0);
}
