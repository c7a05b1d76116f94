#pragma once
/// Sharpness (focus) functions of the thesis, section 4.1.2, plus Tenengrad. Pure functions on
/// 8- or 16-bit single-channel images, on the whole image or a region of interest.
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

enum class SharpnessFunction {
  threshold_absolute_gradient,
  squared_gradient,
  modified_laplacian,
  brenner,
  variance,
  normalized_variance,  ///< default for autofocus (thesis eq. 4.9)
  vollath_autocorrelation,
  std_correlation,
  wavelet1,
  wavelet2,
  range,
  entropy,
  tenengrad,
};

/// All functions, in the thesis' order.
const std::vector<SharpnessFunction>& all_sharpness_functions();
/// Canonical lower-case name, e.g. "normalized_variance".
std::string_view to_string(SharpnessFunction f);
/// Parses a name (canonical, or short aliases such as "nv", "brenner"); nullopt when unknown.
std::optional<SharpnessFunction> parse_sharpness_function(std::string_view name);

/// Score of `image` (CV_8UC1 or CV_16UC1) inside `roi` (empty rect = whole image). Larger is
/// sharper. Throws std::invalid_argument for an empty image, a wrong type or an ROI outside the
/// image; never returns NaN.
double sharpness(const cv::Mat& image, SharpnessFunction f, cv::Rect roi = {});

/// The view of `image` inside `roi` (empty rect = whole image) after checking that the image is
/// a non-empty CV_8UC1/CV_16UC1 and the ROI lies inside it; throws std::invalid_argument with a
/// message starting with `what` otherwise.
cv::Mat checked_region(const cv::Mat& image, cv::Rect roi, std::string_view what);

}  // namespace semservo::vision
