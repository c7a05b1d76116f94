// Directional sharpness against scenes blurred by known elliptical Gaussians.
#include <catch2/catch.hpp>

#include <cmath>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

#include "semservo/vision/directional_sharpness.hpp"
#include "synthetic.hpp"

using namespace semservo::vision;

namespace {
/// The grain scene blurred by a Gaussian with sigmas (sa, sb) px, long axis at psi_deg.
cv::Mat blurred(double sa, double sb, double psi_deg) {
  cv::Mat1f scene = semservo::test::grain_scene(256, 256, 0.5, 5);
  const int r = static_cast<int>(std::ceil(3.5 * std::max(sa, sb)));
  cv::Mat1f k(2 * r + 1, 2 * r + 1);
  const double c = std::cos(psi_deg * M_PI / 180), s = std::sin(psi_deg * M_PI / 180);
  for (int y = -r; y <= r; ++y)
    for (int x = -r; x <= r; ++x) {
      const double a = c * x + s * y, b = -s * x + c * y;
      k(y + r, x + r) =
          static_cast<float>(std::exp(-0.5 * (a * a / (sa * sa) + b * b / (sb * sb))));
    }
  k /= cv::sum(k)[0];
  cv::Mat1f out;
  cv::filter2D(scene, out, -1, k, cv::Point(-1, -1), 0, cv::BORDER_REFLECT_101);
  cv::Mat m;
  out.convertTo(m, CV_8U);
  return m;
}
}  // namespace

TEST_CASE("directional sharpness: the long blur axis, anisotropy and the worst direction",
          "[unit][sharpness]") {
  const DirectionalSharpness round = directional_sharpness(blurred(1.5, 1.5, 0));
  CHECK(round.anisotropy < 0.05);
  for (double psi : {0.0, 30.0, -60.0}) {
    const DirectionalSharpness d = directional_sharpness(blurred(3.0, 1.0, psi));
    CAPTURE(psi);
    CHECK(d.anisotropy > 0.25);
    // The greatest energy lies across the long axis of the blur.
    double across = psi + 90;
    if (across > 90) across -= 180;
    CHECK(std::abs(std::remainder(d.angle_deg - across, 180.0)) < 5);
  }
  // The worst direction follows the larger sigma: a line focus (3, 1) scores below the round
  // probe (2, 2) of the same focal split, which a round-probe score need not do.
  CHECK(directional_sharpness(blurred(3.0, 1.0, 20)).least <
        directional_sharpness(blurred(2.0, 2.0, 0)).least);
  CHECK(directional_sharpness(blurred(2.0, 2.0, 0)).least <
        directional_sharpness(blurred(1.0, 1.0, 0)).least);
}

TEST_CASE("directional sharpness: bad input", "[unit][sharpness]") {
  CHECK_THROWS_AS(directional_sharpness(cv::Mat()), std::invalid_argument);
  CHECK_THROWS_AS(directional_sharpness(cv::Mat(32, 32, CV_32F, cv::Scalar(1))),
                  std::invalid_argument);
  CHECK_THROWS_AS(directional_sharpness(cv::Mat(4, 4, CV_8U, cv::Scalar(1))),
                  std::invalid_argument);
  const DirectionalSharpness black = directional_sharpness(cv::Mat(32, 32, CV_8U, cv::Scalar(0)));
  CHECK(black.least == 0);
  CHECK(black.greatest == 0);
}
