#pragma once
// Helpers shared by the registration sources (not part of the public API).
#include <cstdio>
#include <stdexcept>
#include <string>

#include <opencv2/core.hpp>

namespace semservo::vision::detail {

inline std::string fmt(double v, int decimals) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", decimals, v);
  return buf;
}

/// The ROI to use (empty = whole image); throws std::invalid_argument naming `what` when the
/// image is empty or not single-channel, or the ROI leaves the image.
inline cv::Rect checked_roi(const cv::Mat& image, cv::Rect roi, const char* what) {
  if (image.empty()) throw std::invalid_argument(std::string(what) + " image is empty");
  if (image.channels() != 1)
    throw std::invalid_argument(std::string(what) + " image must be single-channel (got " +
                                std::to_string(image.channels()) + " channels)");
  const cv::Rect full(0, 0, image.cols, image.rows);
  if (roi.area() == 0) return full;
  if ((roi & full) != roi)
    throw std::invalid_argument(
        "ROI " + std::to_string(roi.x) + "," + std::to_string(roi.y) + "," +
        std::to_string(roi.width) + "," + std::to_string(roi.height) + " is outside the " + what +
        " image (" + std::to_string(image.cols) + "x" + std::to_string(image.rows) + ")");
  return roi;
}

/// The region as CV_32F (a copy when a conversion is needed).
inline cv::Mat to_float(const cv::Mat& image, cv::Rect roi) {
  cv::Mat region = image(roi);
  if (region.depth() == CV_32F) return region.isContinuous() ? region : region.clone();
  cv::Mat f;
  region.convertTo(f, CV_32F);
  return f;
}

/// The region as 8-bit, contrast-normalised (mean 128, 40 grey levels per std), so detectors
/// see the same dynamics whatever the bit depth, brightness and contrast.
cv::Mat to_normalised_u8(const cv::Mat& image, cv::Rect roi);

}  // namespace semservo::vision::detail
