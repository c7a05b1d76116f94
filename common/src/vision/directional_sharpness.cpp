#include "semservo/vision/directional_sharpness.hpp"

#include <cmath>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace semservo::vision {

DirectionalSharpness directional_sharpness(const cv::Mat& image, cv::Rect roi) {
  if (image.empty()) throw std::invalid_argument("directional_sharpness: empty image");
  if (image.channels() != 1 || (image.depth() != CV_8U && image.depth() != CV_16U))
    throw std::invalid_argument("directional_sharpness: needs an 8- or 16-bit grey image");
  if (roi.area() == 0) roi = cv::Rect(0, 0, image.cols, image.rows);
  roi &= cv::Rect(0, 0, image.cols, image.rows);
  if (roi.width < 8 || roi.height < 8)
    throw std::invalid_argument("directional_sharpness: the region is under 8 x 8 pixels");
  cv::Mat f;
  image(roi).convertTo(f, CV_32F);
  cv::Mat gx, gy;
  cv::Scharr(f, gx, CV_32F, 1, 0, 1.0 / 32, 0, cv::BORDER_REPLICATE);
  cv::Scharr(f, gy, CV_32F, 0, 1, 1.0 / 32, 0, cv::BORDER_REPLICATE);
  // Without the outermost rows and columns, where the border replication shows.
  const cv::Rect in(1, 1, f.cols - 2, f.rows - 2);
  const double jxx = cv::mean(gx(in).mul(gx(in)))[0];
  const double jyy = cv::mean(gy(in).mul(gy(in)))[0];
  const double jxy = cv::mean(gx(in).mul(gy(in)))[0];
  const double m = cv::mean(f)[0];
  DirectionalSharpness d;
  if (!(m > 0)) return d;
  const double tr = jxx + jyy, det_half = std::hypot(0.5 * (jxx - jyy), jxy);
  d.greatest = (0.5 * tr + det_half) / (m * m);
  d.least = (0.5 * tr - det_half) / (m * m);
  d.angle_deg = 0.5 * std::atan2(2 * jxy, jxx - jyy) * 180 / M_PI;
  d.anisotropy = tr > 0 ? 2 * det_half / tr : 0;
  return d;
}

}  // namespace semservo::vision
