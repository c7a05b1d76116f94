#pragma once
/// Single-image SNR estimators (thesis section 3.2, eq. 3.9-3.13, and better ones).
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

/// What an estimator found. snr_db = 20 log10(signal_std / noise_std).
struct SnrEstimate {
  double snr_db = 0;
  double noise_std = 0;   ///< grey levels of the input image
  double signal_std = 0;  ///< grey levels of the input image
  std::string method;
};

struct SnrOptions {
  std::string method;          ///< empty = the most accurate estimator; "median" = the thesis
  int median_kernel = 5;       ///< thesis method: 3, 5, ..., 17
  bool equalize_histogram = false;
  cv::Rect roi{};              ///< empty = whole image
};

/// Names accepted in SnrOptions::method.
std::vector<std::string> snr_method_names();

/// Estimates the SNR of one 8- or 16-bit image. Throws std::invalid_argument on bad options or
/// an empty image; a constant image gives a finite result (noise_std 0 is reported, snr_db is
/// capped), never NaN.
SnrEstimate estimate_snr(const cv::Mat& image, const SnrOptions& options = {});

}  // namespace semservo::vision
