#include <catch2/catch.hpp>

#include <cmath>
#include <stdexcept>

#include "semservo/vision/sharpness.hpp"
#include "synthetic.hpp"

using namespace semservo::vision;

namespace {
cv::Mat to8(const cv::Mat1f& f) {
  cv::Mat m;
  f.convertTo(m, CV_8U);
  return m;
}
}  // namespace

TEST_CASE("every sharpness function prefers the focused image", "[unit][sharpness]") {
  const cv::Mat focused = to8(semservo::test::grain_scene(256, 256, 0.7, 11));
  const cv::Mat blurred = to8(semservo::test::grain_scene(256, 256, 3.0, 11));
  for (auto f : all_sharpness_functions()) {
    INFO(to_string(f));
    // Blur spreads the two-level histogram of a clean scene over intermediate grey levels, so
    // entropy rises when it should fall: it is a poor focus measure (Sun et al. 2005).
    if (f == SharpnessFunction::entropy) continue;
    const double a = sharpness(focused, f);
    const double b = sharpness(blurred, f);
    CHECK(std::isfinite(a));
    CHECK(a > b);
  }
}

TEST_CASE("sharpness functions peak at best focus over a blur sweep", "[unit][sharpness]") {
  // Noisy sweep, sigma of the defocus blur 0..3 px: the maximum must be at zero defocus.
  for (auto f :
       {SharpnessFunction::normalized_variance, SharpnessFunction::modified_laplacian,
        SharpnessFunction::brenner, SharpnessFunction::vollath_autocorrelation,
        SharpnessFunction::wavelet1, SharpnessFunction::wavelet2, SharpnessFunction::tenengrad}) {
    INFO(to_string(f));
    int best = -1;
    double best_score = -1e300;
    for (int k = 0; k <= 6; ++k) {
      const double defocus = 0.5 * k;
      const double sigma = std::sqrt(1.0 + defocus * defocus);
      const cv::Mat img = semservo::test::add_noise(semservo::test::grain_scene(256, 256, sigma, 5),
                                                    4.0, 100 + k, CV_8U);
      const double s = sharpness(img, f);
      if (s > best_score) {
        best_score = s;
        best = k;
      }
    }
    CHECK(best == 0);
  }
}

TEST_CASE("sharpness values match hand-computed ones", "[unit][sharpness]") {
  // Columns alternate 0, 10: every horizontal step is 10, every step of 2 is 0.
  cv::Mat1b img(4, 6);
  for (int y = 0; y < 4; ++y)
    for (int x = 0; x < 6; ++x) img(y, x) = (x % 2) ? 10 : 0;
  CHECK(sharpness(img, SharpnessFunction::threshold_absolute_gradient) == Approx(10.0));
  CHECK(sharpness(img, SharpnessFunction::squared_gradient) == Approx(100.0));
  CHECK(sharpness(img, SharpnessFunction::brenner) == Approx(0.0));
  CHECK(sharpness(img, SharpnessFunction::variance) == Approx(25.0));
  CHECK(sharpness(img, SharpnessFunction::normalized_variance) == Approx(5.0));
  CHECK(sharpness(img, SharpnessFunction::range) == Approx(10.0));
  CHECK(sharpness(img, SharpnessFunction::entropy) == Approx(1.0));
  // lag-1 products are all 0, mean 5: std correlation = -25; lag-2 products are 0 or 100.
  CHECK(sharpness(img, SharpnessFunction::std_correlation) == Approx(-25.0));
  CHECK(sharpness(img, SharpnessFunction::vollath_autocorrelation) == Approx(-50.0));
  // Haar: each 2x2 block is [0 10; 0 10]: |HL| = 10, LH = HH = 0.
  CHECK(sharpness(img, SharpnessFunction::wavelet1) == Approx(10.0));
  CHECK(sharpness(img, SharpnessFunction::wavelet2) == Approx(0.0).margin(1e-12));
  // Steps of one grey level are below the threshold of the thresholded gradients.
  cv::Mat1b ramp(3, 8);
  for (int x = 0; x < 8; ++x) ramp.col(x).setTo(x);
  CHECK(sharpness(ramp, SharpnessFunction::threshold_absolute_gradient) == 0.0);
  CHECK(sharpness(ramp, SharpnessFunction::squared_gradient) == 0.0);
  CHECK(sharpness(ramp, SharpnessFunction::modified_laplacian) == Approx(0.0));
}

TEST_CASE("16-bit images give the 8-bit scores scaled by the grey-level factor",
          "[unit][sharpness]") {
  const cv::Mat img8 =
      semservo::test::add_noise(semservo::test::grain_scene(128, 128, 1.0, 3), 3.0, 9, CV_8U);
  cv::Mat img16;
  img8.convertTo(img16, CV_16U, 257.0);
  using F = SharpnessFunction;
  CHECK(sharpness(img16, F::variance) == Approx(257.0 * 257.0 * sharpness(img8, F::variance)));
  CHECK(sharpness(img16, F::normalized_variance) ==
        Approx(257.0 * sharpness(img8, F::normalized_variance)));
  CHECK(sharpness(img16, F::brenner) == Approx(257.0 * sharpness(img8, F::brenner)));
  CHECK(sharpness(img16, F::modified_laplacian) ==
        Approx(257.0 * sharpness(img8, F::modified_laplacian)));
  CHECK(sharpness(img16, F::tenengrad) == Approx(257.0 * 257.0 * sharpness(img8, F::tenengrad)));
  CHECK(sharpness(img16, F::entropy) == Approx(sharpness(img8, F::entropy)));
  // A saturated 16-bit image is finite everywhere.
  cv::Mat1w sat(64, 64, std::uint16_t(65535));
  sat(cv::Rect(10, 10, 20, 20)).setTo(0);
  for (auto f : all_sharpness_functions()) {
    INFO(to_string(f));
    CHECK(std::isfinite(sharpness(sat, f)));
  }
}

TEST_CASE("sharpness on an ROI equals sharpness of the cropped image", "[unit][sharpness]") {
  const cv::Mat img =
      semservo::test::add_noise(semservo::test::grain_scene(128, 96, 1.0, 4), 3.0, 2, CV_8U);
  const cv::Rect roi(17, 9, 40, 33);
  const cv::Mat crop = img(roi).clone();
  for (auto f : all_sharpness_functions()) {
    INFO(to_string(f));
    CHECK(sharpness(img, f, roi) == Approx(sharpness(crop, f)));
  }
}

TEST_CASE("sharpness edge cases give clear errors or finite values", "[unit][sharpness]") {
  const cv::Mat1b constant(32, 32, std::uint8_t(77));
  const cv::Mat1b black(32, 32, std::uint8_t(0));
  for (auto f : all_sharpness_functions()) {
    INFO(to_string(f));
    CHECK(std::isfinite(sharpness(constant, f)));
    CHECK(std::isfinite(sharpness(black, f)));
  }
  CHECK(sharpness(constant, SharpnessFunction::normalized_variance) == 0.0);
  CHECK(sharpness(black, SharpnessFunction::normalized_variance) == 0.0);
  CHECK_THROWS_AS(sharpness(cv::Mat(), SharpnessFunction::variance), std::invalid_argument);
  CHECK_THROWS_WITH(sharpness(cv::Mat(), SharpnessFunction::variance),
                    Catch::Contains("empty image"));
  CHECK_THROWS_WITH(sharpness(cv::Mat1f(8, 8, 0.f), SharpnessFunction::variance),
                    Catch::Contains("8- or 16-bit"));
  CHECK_THROWS_WITH(sharpness(constant, SharpnessFunction::variance, cv::Rect(20, 20, 20, 20)),
                    Catch::Contains("outside"));
  CHECK_THROWS_WITH(sharpness(constant, SharpnessFunction::variance, cv::Rect(-1, 0, 4, 4)),
                    Catch::Contains("outside"));
  CHECK_THROWS_WITH(sharpness(constant, SharpnessFunction::brenner, cv::Rect(0, 0, 2, 2)),
                    Catch::Contains("too small"));
  CHECK_THROWS_WITH(
      sharpness(constant, SharpnessFunction::modified_laplacian, cv::Rect(0, 0, 3, 2)),
      Catch::Contains("too small"));
  // A 1x1 ROI is fine for the statistics that need no neighbours.
  CHECK(sharpness(constant, SharpnessFunction::variance, cv::Rect(3, 3, 1, 1)) == 0.0);
}

TEST_CASE("sharpness names parse and round-trip", "[unit][sharpness]") {
  for (auto f : all_sharpness_functions()) {
    CHECK(parse_sharpness_function(to_string(f)) == f);
  }
  CHECK(all_sharpness_functions().size() == 13);
  CHECK(parse_sharpness_function("nv") == SharpnessFunction::normalized_variance);
  CHECK(parse_sharpness_function("Wavelet-1") == SharpnessFunction::wavelet1);
  CHECK(parse_sharpness_function("laplacian") == SharpnessFunction::modified_laplacian);
  CHECK_FALSE(parse_sharpness_function("sharpest").has_value());
}
