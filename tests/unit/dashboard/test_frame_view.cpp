// The dashboard's picture of a frame: raw unless the corrected view is asked for, and the frame
// itself never changed (SNR, drift and tasks read it).
#include <catch2/catch.hpp>

#include <cmath>

#include <opencv2/imgproc.hpp>

#include "semservo/dashboard/live_feed.hpp"

using namespace semservo;

namespace {

/// A blurred grain field with a known offset on every row, 8-bit.
struct Striped {
  cv::Mat1f clean;
  cv::Mat raw;
};

Striped striped_frame() {
  cv::RNG rng(3);
  Striped s;
  s.clean = cv::Mat1f(300, 320, 60.0f);
  for (int i = 0; i < 160; ++i)
    cv::circle(s.clean, {rng.uniform(0, 320), rng.uniform(0, 300)}, rng.uniform(3, 9),
               cv::Scalar(rng.uniform(110.0, 160.0)), cv::FILLED);
  cv::GaussianBlur(s.clean, s.clean, cv::Size(), 1.2);
  cv::Mat1f noisy(s.clean.size());
  rng.fill(noisy, cv::RNG::NORMAL, 0.0, 2.0);
  noisy += s.clean;
  for (int y = 0; y < noisy.rows; ++y) noisy.row(y) += rng.gaussian(5.0);
  noisy.convertTo(s.raw, CV_8U);
  return s;
}

double rms_to(const cv::Mat& img8, const cv::Mat1f& clean) {
  cv::Mat1f d;
  img8.convertTo(d, CV_32F);
  d -= clean;
  return std::sqrt(cv::mean(d.mul(d))[0]);
}

}  // namespace

TEST_CASE("the raw view is the frame, the destriped view is a separate, corrected picture",
          "[unit][dashboard][destripe]") {
  const Striped s = striped_frame();
  const cv::Mat before = s.raw.clone();
  const auto raw = dashboard::frame_view(s.raw, 640, false);
  CHECK_FALSE(raw.destriped);
  REQUIRE(raw.img8.size() == s.raw.size());
  CHECK(cv::norm(raw.img8, s.raw, cv::NORM_INF) == 0);

  const auto cor = dashboard::frame_view(s.raw, 640, true);
  CHECK(cor.destriped);
  REQUIRE(cor.img8.size() == s.raw.size());
  CHECK(cor.rows_corrected > s.raw.rows / 2);
  CHECK(cor.stripe_std == Approx(5.0).margin(1.5));
  CHECK(rms_to(cor.img8, s.clean) < 0.6 * rms_to(raw.img8, s.clean));
  // The frame the tasks read is untouched.
  CHECK(cv::norm(s.raw, before, cv::NORM_INF) == 0);
}

TEST_CASE("the destriped view of a 16-bit frame is downscaled and mapped to 8 bits",
          "[unit][dashboard][destripe]") {
  const Striped s = striped_frame();
  cv::Mat raw16;
  s.raw.convertTo(raw16, CV_16U, 257.0);
  const auto v = dashboard::frame_view(raw16, 160, true);
  CHECK(v.img8.type() == CV_8UC1);
  CHECK(v.img8.cols == 160);
  CHECK(v.scale == Approx(0.5));
}
