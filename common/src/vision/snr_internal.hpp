#pragma once
// Shared between the SNR estimators' translation units (snr.cpp, snr_structure.cpp).
#include <string_view>

#include <opencv2/core.hpp>

#include "semservo/vision/snr.hpp"

namespace semservo::vision::detail {

/// White-noise gain of the 6th-order difference [1 -6 15 -20 15 -6 1] along one axis.
inline constexpr double kBinomial6AxisGain = 924.0;
/// Noise correlated along x is cut by the x part of the 2-D difference; when its white-noise
/// gain falls below 1/kFastScanCorrelationRatio of 924 the slow-scan estimate is used instead.
inline constexpr double kFastScanCorrelationRatio = 3.0;

/// SNR in dB from the two variances, with the documented caps instead of +-inf/NaN.
SnrEstimate make_estimate(double signal_var, double noise_var, std::string_view method);

/// Noise variance from the separable 2-D 6th-order difference (white noise).
double noise_var_highpass(const cv::Mat& m);

/// The default estimator: white plus line-correlated noise (snr.hpp, "highpass").
SnrEstimate structured_snr(const cv::Mat& m, double total_variance);

}  // namespace semservo::vision::detail
