#pragma once
// Per-method engines behind Registrar (not part of the public API).
#include <string>
#include <vector>

#include <opencv2/features2d.hpp>

#include "semservo/vision/registration.hpp"

namespace semservo::vision::detail {

/// Rotation and scale of a current region relative to the reference, from their Fourier
/// magnitudes alone (translation-invariant). rotation_deg is ambiguous by 180 deg.
struct RotationScale {
  bool ok = false;
  double rotation_deg = 0;
  double scale = 1;
  double confidence = 0;  ///< significance of the log-polar correlation peak
  std::string reason;     ///< why there is no estimate (ok false)
};

/// The log-polar magnitude spectrum of a reference region (eq. 5.36-5.37), kept so that each
/// current region costs one DFT, one polar resampling and one small phase correlation.
class LogPolarSpectrum {
 public:
  LogPolarSpectrum(const LogPolarOptions& options, const PhaseCorrelationOptions& phase);
  /// region: CV_32F, at least 32x32 px.
  void set_reference(const cv::Mat& region);
  /// region: CV_32F, the reference's size.
  RotationScale estimate(const cv::Mat& region);

 private:
  cv::Mat log_polar(const cv::Mat& region);
  void prepare();  ///< the reference's spectrum, from pending_
  LogPolarOptions options_;
  PhaseCorrelator lp_;
  cv::Size size_;
  cv::Mat hann_, emphasis_;
  cv::Point2f centre_;
  double max_radius_ = 0, klog_ = 0;
  int nrho_ = 0;
  cv::Rect band_;
  cv::Mat pending_;  ///< the reference region
  bool have_ref_ = false, ready_ = false;
};

/// Keypoint registration with a cached reference (keypoints and descriptors).
class KeypointEngine {
 public:
  KeypointEngine(RegistrationMethod method, KeypointOptions options, PhaseCorrelationOptions phase);
  void set_reference(const cv::Mat& reference, cv::Rect roi);
  Registration estimate(const cv::Mat& current);

 private:
  /// Detects on u8 smoothed into `smooth` (kept for the sub-pixel step).
  void detect(const cv::Mat& u8, std::vector<cv::KeyPoint>& kps, cv::Mat& desc, cv::Mat& smooth);
  /// Fits options_.model to src -> dst with RANSAC at threshold_px; empty when it fails.
  cv::Mat fit_model(const std::vector<cv::Point2f>& src, const std::vector<cv::Point2f>& dst,
                    double threshold_px, std::vector<unsigned char>& mask) const;
  cv::Matx33d refine(const cv::Mat& current, const cv::Matx33d& H);
  RegistrationMethod method_;
  KeypointOptions options_;
  cv::Ptr<cv::Feature2D> detector_, extractor_;
  cv::Ptr<cv::DescriptorMatcher> matcher_;
  int norm_ = cv::NORM_HAMMING;
  PhaseCorrelationOptions phase_;
  PhaseCorrelator refiner_;
  std::vector<PhaseCorrelator> blocks_;
  std::vector<cv::Rect> block_rects_;
  cv::Rect roi_;
  std::vector<cv::KeyPoint> ref_kps_;
  cv::Mat ref_desc_;
  cv::Mat ref_smooth_;  ///< the reference ROI as the detector saw it (8-bit, smoothed)
  bool have_ref_ = false;
};

}  // namespace semservo::vision::detail
