// Correction by inverse mapping, the thesis' MSE-on-ROI and disparity metrics, drift prediction.
#include <catch2/catch.hpp>

#include <cmath>

#include <opencv2/imgproc.hpp>

#include "semservo/vision/drift_model.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/warp.hpp"
#include "synthetic_sem.hpp"

using namespace semservo::vision;

TEST_CASE(
    "correct_drift undoes a known sub-pixel shift and MSE on the 90% ROI drops to the noise floor",
    "[unit]") {
  const cv::Mat clean = semservo::testing::render_gold_on_carbon(320, 5);
  const cv::Mat ref_f = semservo::testing::crop_centre(clean, 256);
  const cv::Mat cur_f =
      semservo::testing::crop_centre(semservo::testing::fourier_shift(clean, 6.4, -3.7), 256);
  cv::Mat ref, cur;
  ref_f.convertTo(ref, CV_8U, 255.0);
  cur_f.convertTo(cur, CV_8U, 255.0);
  const cv::Matx33d H(1, 0, 6.4, 0, 1, -3.7, 0, 0, 1);
  const CorrectedImage c = correct_drift(cur, H, cv::INTER_CUBIC);
  REQUIRE(c.image.size() == cur.size());
  REQUIRE(c.image.type() == cur.type());
  // Corrected(p) = current(p + d): defined where p + d stays inside, i.e. x <= 255 - 6.4, y >= 3.7.
  CHECK(c.valid_mask.at<uchar>(100, 248) == 255);
  CHECK(c.valid_mask.at<uchar>(100, 250) == 0);
  CHECK(c.valid_mask.at<uchar>(3, 100) == 0);
  CHECK(c.valid_mask.at<uchar>(5, 100) == 255);
  CHECK(c.valid_rect.x == 0);
  CHECK(c.valid_rect.y == 4);
  CHECK(c.valid_rect.br().x <= 250);
  CHECK(c.valid_rect.br().x >= 248);
  const cv::Rect roi = evaluation_roi(c, 0.9);
  CHECK(roi.area() == Approx(0.9 * c.valid_rect.area()).epsilon(0.02));
  CHECK((roi & c.valid_rect) == roi);
  const double mse_after = mse_on_roi(ref, c.image, roi);
  const double mse_before = mse_on_roi(ref, cur, roi);
  INFO("MSE before " << mse_before << " after " << mse_after);
  CHECK(mse_after < 2.0);  // 8-bit rounding and interpolation only
  CHECK(mse_before > 100 * mse_after);

  const DisparityMap d = disparity_map(ref, c.image, roi, 64, 32);
  CHECK(d.dx_px.rows > 3);
  CHECK(d.rms_px < 0.1);
  // A correction that is off by (0.6, -0.3) px leaves that residual everywhere.
  const CorrectedImage off =
      correct_drift(cur, cv::Matx33d(1, 0, 5.8, 0, 1, -3.4, 0, 0, 1), cv::INTER_CUBIC);
  const DisparityMap raw = disparity_map(ref, off.image, evaluation_roi(off), 64, 32);
  CHECK(raw.rms_px == Approx(std::hypot(0.6, 0.3)).margin(0.08));
  CHECK(raw.refused == 0);
  CHECK_FALSE(render_disparity(d).empty());
}

TEST_CASE("correct_drift with a rotation from registration restores the reference", "[unit]") {
  std::mt19937 rng(4);
  const cv::Mat render = semservo::testing::render_gold_on_carbon(560, 17);
  cv::Matx23d truth;
  const cv::Mat cur = semservo::testing::degrade(
      semservo::testing::rotate_translate_crop(render, 384, 2.0, 3.0, -1.0, &truth), 25, 1, 1, rng);
  const cv::Mat ref =
      semservo::testing::degrade(semservo::testing::crop_centre(render, 384), 25, 1, 1, rng);
  RegistrationOptions o;
  o.method = RegistrationMethod::LogPolar;
  const Registration r = register_images(ref, cur, o);
  REQUIRE(r.ok);
  const CorrectedImage c = correct_drift(cur, r.H);
  const cv::Rect roi = evaluation_roi(c);
  REQUIRE(roi.area() > 0);
  CHECK(mse_on_roi(ref, c.image, roi) < 0.2 * mse_on_roi(ref, cur, roi));
}

TEST_CASE("warp and metric inputs are checked", "[unit]") {
  CHECK_THROWS_AS(correct_drift(cv::Mat(), cv::Matx33d::eye()), std::invalid_argument);
  CHECK_THROWS_AS(correct_drift(cv::Mat(10, 10, CV_8U), cv::Matx33d::zeros()),
                  std::invalid_argument);
  CHECK_THROWS_AS(mse_on_roi(cv::Mat(10, 10, CV_8U), cv::Mat(10, 12, CV_8U), cv::Rect(0, 0, 5, 5)),
                  std::invalid_argument);
  CHECK_THROWS_AS(mse_on_roi(cv::Mat(10, 10, CV_8U), cv::Mat(10, 10, CV_8U), cv::Rect()),
                  std::invalid_argument);
}

TEST_CASE("linear drift model recovers a constant velocity and predicts between estimates",
          "[unit]") {
  LinearDriftModel m(8);
  CHECK(m.predict(1.0).samples == 0);
  m.add({0.0, 0.0, 0.0});
  CHECK(m.predict(5.0).dx_px == 0.0);  // one sample: hold it
  std::mt19937 rng(1);
  std::normal_distribution<double> n(0, 0.02);
  for (int k = 1; k <= 20; ++k) {
    const double t = 30.0 * k;
    m.add({t, -0.05 * t + n(rng), 0.035 * t + n(rng), 0.0, 1.0});
  }
  const DriftPrediction p = m.predict(615.0);
  CHECK(p.samples == 8);
  CHECK(p.vx_px_per_s == Approx(-0.05).margin(0.001));
  CHECK(p.vy_px_per_s == Approx(0.035).margin(0.001));
  CHECK(p.dx_px == Approx(-0.05 * 615).margin(0.05));
  CHECK(p.dy_px == Approx(0.035 * 615).margin(0.05));
  CHECK_THROWS_AS(m.add({10.0, 0, 0}), std::invalid_argument);  // time went backwards
  CHECK_THROWS_AS(LinearDriftModel(1), std::invalid_argument);
}
