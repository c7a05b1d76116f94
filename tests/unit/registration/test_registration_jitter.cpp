// Drift registration under scan-line jitter (issue O, item 3): phase correlation's translation
// error from jitter is a weighted mean of the lines' shifts, sigma_j sqrt(2 / H_eff) in x and
// second order in y (tools/experiments/jitter_rig.hpp, docs/results/drift.md "Under scan-line
// jitter"). Checked first on known line shifts of simulator frames (the prediction itself), then
// on the simulator's own jitter against its true drift (the error stays within the white-noise
// error plus the predicted share).
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <tuple>
#include <vector>

#include "jitter_rig.hpp"
#include "semservo/vision/registration.hpp"

using namespace semservo;

TEST_CASE("predicted jitter share matches phase correlation on known line shifts", "[unit][sim]") {
  const int size = GENERATE(512, 256);
  const auto c = experiments::line_shift_check(experiments::sim_noise_fields(size, 11), 0.3, 40, 5);
  INFO(size << " lines: measured x " << c.measured_x_px << " y " << c.measured_y_px
            << " px; predicted x " << c.predicted.x_px << " y " << c.predicted.y_px << " px, H_eff "
            << c.predicted.lines_eff);
  REQUIRE(c.ok);
  // 40 draws measure an RMS to about 11 % (1 sd); 0.75..1.33 is about 2.5 sd either way.
  CHECK(c.measured_x_px >= 0.75 * c.predicted.x_px);
  CHECK(c.measured_x_px <= 1.33 * c.predicted.x_px);
  // Lines weighted by their gradient energy and the taper: fewer effective lines than lines.
  CHECK(c.predicted.lines_eff < size);
  CHECK(c.predicted.lines_eff > 0.3 * size);
  // y only through the lines' x/y gradient cross terms: far below x.
  CHECK(c.measured_y_px < 0.5 * c.measured_x_px);
  CHECK(c.predicted.y_px < 0.5 * c.predicted.x_px);
}

TEST_CASE("drift error under 0.3 px scan-line jitter stays within white-noise error + share",
          "[unit][sim]") {
  using E = experiments::JitterPairErrors;
  using experiments::rms_of;
  using experiments::rms_predicted;
  experiments::JitterPairSetup s;  // the drift set-up: 512 lines, 360 ns, 10,000x
  s.seed = 7;
  const double sigma = 0.3;
  const int pairs = 16;
  const auto v = experiments::jitter_pairs(s, sigma, pairs);
  for (const auto& e : v) REQUIRE(e.ok);

  // Noise-free, the pairs with and without jitter differ by the jitter alone: its share in x
  // is the prediction. 16 pairs measure an RMS to about 18 % (1 sd), and 16 pairs of draws may
  // sit 2-3 sd off (seeds 7 and 11 do, low): 0.45..1.6 is 3 sd either way.
  const double cx = experiments::rms_of_difference(v, &E::clean_jitter, &E::clean_white, 0);
  const double cy = experiments::rms_of_difference(v, &E::clean_jitter, &E::clean_white, 1);
  const double pcx = rms_predicted(v, &E::predicted_clean, 0);
  INFO("noise-free jitter part x " << cx << " y " << cy << " px, predicted x " << pcx);
  CHECK(cx >= 0.45 * pcx);
  CHECK(cx <= 1.5 * pcx);
  CHECK(cy < 0.5 * cx);  // x is what jitter moves

  // At the operating point: RMS error with jitter <= white-noise error + k x predicted share.
  // k = 2: the excess over the white error is the prediction up to sampling (drift.md); with 16
  // pairs each RMS carries about 18 % (1 sd), so k = 2 is over 5 sd above the expected share,
  // and a share 10 x the prediction (0.2 px at 512 lines) fails it by far.
  const double k = 2;
  for (auto [white, jit, name] :
       {std::tuple{&E::phase_white, &E::phase_jitter, "phase correlation"},
        std::tuple{&E::default_white, &E::default_jitter, "default registration"}}) {
    const double wx = rms_of(v, white, 0), wy = rms_of(v, white, 1);
    const double jx = rms_of(v, jit, 0), jy = rms_of(v, jit, 1);
    const double px = rms_predicted(v, &E::predicted, 0);
    const double excess_x = std::sqrt(std::max(0.0, jx * jx - wx * wx));
    const double excess_y = std::sqrt(std::max(0.0, jy * jy - wy * wy));
    INFO(name << ": white x " << wx << " y " << wy << ", with jitter x " << jx << " y " << jy
              << " px, predicted share x " << px);
    CHECK(jx <= wx + k * px);
    CHECK(excess_x >= 0.3 * px);  // the jitter is there and shows
    CHECK(excess_x > excess_y);   // and x is affected more than y
    CHECK(jy < jx);
  }
}

TEST_CASE("jitter prediction refuses bad input, naming it", "[unit]") {
  const cv::Mat a(64, 64, CV_32F, cv::Scalar(1)), b(32, 64, CV_32F, cv::Scalar(1));
  CHECK_THROWS_WITH(experiments::predicted_jitter_share(a, a, b, 0.3), Catch::Contains("one size"));
  CHECK_THROWS_WITH(experiments::predicted_jitter_share(a, a, a, -1),
                    Catch::Contains("sigma_j_px"));
  CHECK_THROWS_WITH(experiments::shift_lines(a, std::vector<double>(3)),
                    Catch::Contains("one shift per line"));
}

TEST_CASE("shift_lines moves each line by its own sub-pixel shift", "[unit]") {
  // A smooth periodic line: a Fourier shift is exact, so each line equals the shifted cosine.
  cv::Mat img(4, 64, CV_32F);
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 64; ++x)
      img.at<float>(y, x) = static_cast<float>(std::cos(2 * M_PI * 3 * x / 64.0));
  const std::vector<double> s = {0, 0.25, -0.5, 1.3};
  const cv::Mat out = experiments::shift_lines(img, s);
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 64; ++x)
      REQUIRE(out.at<float>(y, x) ==
              Approx(std::cos(2 * M_PI * 3 * (x - s[static_cast<size_t>(y)]) / 64.0)).margin(1e-5));
}
