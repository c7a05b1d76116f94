// Drift correction by inverse mapping (eq. 3.21), MSE on the valid ROI (eq. 3.25) and the
// disparity map (figure 3.25).
#include "semservo/vision/warp.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

#include "semservo/vision/registration.hpp"

namespace semservo::vision {
namespace {

bool is_affine(const cv::Matx33d& H) {
  return std::abs(H(2, 0)) < 1e-12 && std::abs(H(2, 1)) < 1e-12 && std::abs(H(2, 2) - 1) < 1e-12;
}

cv::Point2d apply(const cv::Matx33d& H, double x, double y) {
  const double w = H(2, 0) * x + H(2, 1) * y + H(2, 2);
  return {(H(0, 0) * x + H(0, 1) * y + H(0, 2)) / w, (H(1, 0) * x + H(1, 1) * y + H(1, 2)) / w};
}

}  // namespace

CorrectedImage correct_drift(const cv::Mat& current, const cv::Matx33d& H, int interpolation) {
  if (current.empty()) throw std::invalid_argument("correct_drift: current image is empty");
  if (std::abs(cv::determinant(H)) < 1e-12)
    throw std::invalid_argument("correct_drift: H is singular");
  CorrectedImage out;
  const int flags = interpolation | cv::WARP_INVERSE_MAP;
  // The mask marks reference pixels whose source H p falls inside the current image. It is
  // the nearest-neighbour warp of a ones image whose outermost rows and columns are zero, so a
  // pixel is valid when H p lies in [0.5, w-1.5] x [0.5, h-1.5]: inside by construction
  // (conservative by half a pixel) and half the cost of an interpolated mask.
  cv::Mat ones(current.size(), CV_8U, cv::Scalar(255));
  ones.row(0).setTo(0);
  ones.row(ones.rows - 1).setTo(0);
  ones.col(0).setTo(0);
  ones.col(ones.cols - 1).setTo(0);
  const bool translation =
      is_affine(H) && H(0, 0) == 1 && H(1, 1) == 1 && H(0, 1) == 0 && H(1, 0) == 0;
  if (translation) {
    // Pure translation: the valid region is a rectangle, no need to warp a mask.
    const cv::Mat A = (cv::Mat_<double>(2, 3) << 1, 0, H(0, 2), 0, 1, H(1, 2));
    cv::warpAffine(current, out.image, A, current.size(), flags, cv::BORDER_CONSTANT, 0);
    out.valid_mask = cv::Mat::zeros(current.size(), CV_8U);
    const int x0 = std::max(0, static_cast<int>(std::ceil(-H(0, 2) - 1e-9)));
    const int y0 = std::max(0, static_cast<int>(std::ceil(-H(1, 2) - 1e-9)));
    const int x1 =
        std::min(current.cols - 1, static_cast<int>(std::floor(current.cols - 1 - H(0, 2) + 1e-9)));
    const int y1 =
        std::min(current.rows - 1, static_cast<int>(std::floor(current.rows - 1 - H(1, 2) + 1e-9)));
    if (x1 >= x0 && y1 >= y0) {
      out.valid_rect = cv::Rect(x0, y0, x1 - x0 + 1, y1 - y0 + 1);
      out.valid_mask(out.valid_rect).setTo(255);
    }
    return out;
  }
  if (is_affine(H)) {
    const cv::Mat A =
        (cv::Mat_<double>(2, 3) << H(0, 0), H(0, 1), H(0, 2), H(1, 0), H(1, 1), H(1, 2));
    cv::warpAffine(current, out.image, A, current.size(), flags, cv::BORDER_CONSTANT, 0);
    cv::warpAffine(ones, out.valid_mask, A, current.size(),
                   cv::INTER_NEAREST | cv::WARP_INVERSE_MAP, cv::BORDER_CONSTANT, 0);
  } else {
    cv::warpPerspective(current, out.image, cv::Mat(H), current.size(), flags, cv::BORDER_CONSTANT,
                        0);
    cv::warpPerspective(ones, out.valid_mask, cv::Mat(H), current.size(),
                        cv::INTER_NEAREST | cv::WARP_INVERSE_MAP, cv::BORDER_CONSTANT, 0);
  }
  // Valid region = H^-1(current rectangle) clipped to the image. For a near-rigid H an inscribed
  // axis-aligned rectangle is bounded by the inner corners of that quadrilateral.
  const cv::Matx33d Hi = H.inv();
  const double w1 = current.cols - 1, h1 = current.rows - 1;
  const cv::Point2d tl = apply(Hi, 0, 0), tr = apply(Hi, w1, 0), bl = apply(Hi, 0, h1),
                    br = apply(Hi, w1, h1);
  int x0 = static_cast<int>(std::ceil(std::max({tl.x, bl.x, 0.0})));
  int x1 = static_cast<int>(std::floor(std::min({tr.x, br.x, w1})));
  int y0 = static_cast<int>(std::ceil(std::max({tl.y, tr.y, 0.0})));
  int y1 = static_cast<int>(std::floor(std::min({bl.y, br.y, h1})));
  // Shrink until every pixel is valid (guards strong rotations and interpolation edges).
  while (x1 > x0 && y1 > y0) {
    const cv::Rect r(x0, y0, x1 - x0 + 1, y1 - y0 + 1);
    if (cv::countNonZero(out.valid_mask(r)) == r.area()) {
      out.valid_rect = r;
      break;
    }
    ++x0, ++y0, --x1, --y1;
  }
  return out;
}

cv::Rect evaluation_roi(const CorrectedImage& corrected, double area_fraction) {
  if (area_fraction <= 0 || area_fraction > 1)
    throw std::invalid_argument("evaluation_roi: area_fraction must be in (0, 1]");
  const cv::Rect v = corrected.valid_rect;
  if (v.area() == 0) return {};
  const double k = std::sqrt(area_fraction);
  const int w = std::max(1, static_cast<int>(std::floor(v.width * k)));
  const int h = std::max(1, static_cast<int>(std::floor(v.height * k)));
  return {v.x + (v.width - w) / 2, v.y + (v.height - h) / 2, w, h};
}

double mse_on_roi(const cv::Mat& reference, const cv::Mat& corrected, cv::Rect roi) {
  if (reference.size() != corrected.size() || reference.type() != corrected.type())
    throw std::invalid_argument("mse_on_roi: reference and corrected differ in size or type");
  if (roi.area() == 0)
    throw std::invalid_argument("mse_on_roi: empty ROI (nothing valid to compare)");
  if ((roi & cv::Rect(0, 0, reference.cols, reference.rows)) != roi)
    throw std::invalid_argument("mse_on_roi: ROI outside the image");
  cv::Mat a, b;
  reference(roi).convertTo(a, CV_64F);
  corrected(roi).convertTo(b, CV_64F);
  const cv::Mat d = a - b;
  return d.dot(d) / static_cast<double>(roi.area());
}

DisparityMap disparity_map(const cv::Mat& reference, const cv::Mat& corrected, cv::Rect roi,
                           int block_px, int step_px) {
  if (reference.size() != corrected.size())
    throw std::invalid_argument("disparity_map: reference and corrected differ in size");
  if (block_px < 16 || step_px < 1)
    throw std::invalid_argument("disparity_map: block_px >= 16, step_px >= 1");
  if (roi.area() == 0) roi = cv::Rect(0, 0, reference.cols, reference.rows);
  DisparityMap m;
  m.roi = roi;
  m.block_px = block_px;
  m.step_px = step_px;
  const int nx = roi.width >= block_px ? (roi.width - block_px) / step_px + 1 : 0;
  const int ny = roi.height >= block_px ? (roi.height - block_px) / step_px + 1 : 0;
  m.dx_px = cv::Mat(ny, nx, CV_32F, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  m.dy_px = m.dx_px.clone();
  PhaseCorrelationOptions o;
  o.taper_fraction = 0.25;
  o.min_peak_significance = 5.0;
  o.max_shift_fraction = 0.25;
  o.measure_plans = false;
  PhaseCorrelator pc(o);
  double sum2 = 0;
  int n = 0;
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i) {
      const cv::Rect b(roi.x + i * step_px, roi.y + j * step_px, block_px, block_px);
      const Registration r = pc.estimate(reference, corrected, b);
      if (!r.ok) {
        ++m.refused;
        continue;
      }
      m.dx_px.at<float>(j, i) = static_cast<float>(r.dx_px);
      m.dy_px.at<float>(j, i) = static_cast<float>(r.dy_px);
      sum2 += r.dx_px * r.dx_px + r.dy_px * r.dy_px;
      ++n;
    }
  m.rms_px = n ? std::sqrt(sum2 / n) : 0.0;
  return m;
}

cv::Mat render_disparity(const DisparityMap& map, double scale_px) {
  if (map.dx_px.empty()) return {};
  cv::Mat hsv(map.dx_px.size(), CV_8UC3);
  for (int y = 0; y < hsv.rows; ++y)
    for (int x = 0; x < hsv.cols; ++x) {
      const float dx = map.dx_px.at<float>(y, x), dy = map.dy_px.at<float>(y, x);
      cv::Vec3b& p = hsv.at<cv::Vec3b>(y, x);
      if (std::isnan(dx)) {
        p = cv::Vec3b(0, 0, 40);
        continue;
      }
      const double ang = std::atan2(dy, dx) * 90.0 / M_PI + 90.0;  // 0..180 (OpenCV hue)
      const double mag = std::min(1.0, std::hypot(dx, dy) / scale_px);
      p = cv::Vec3b(static_cast<uchar>(ang), 255, static_cast<uchar>(255 * mag));
    }
  cv::Mat bgr, big;
  cv::cvtColor(hsv, bgr, cv::COLOR_HSV2BGR);
  cv::resize(bgr, big, map.roi.size(), 0, 0, cv::INTER_NEAREST);
  return big;
}

}  // namespace semservo::vision
