#pragma once
// Per-method engines behind Registrar (not part of the public API).
#include <memory>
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

/// Forward real DFT of a CV_32F image (continuous or not) through the process-wide FFTW plans of
/// phase correlation: the half spectrum, rows x (cols / 2 + 1), CV_32FC2, into `half`.
void forward_real_dft(const cv::Mat& f32, cv::Mat& half, bool measure_plans);

/// The log-polar magnitude spectrum of a reference region (eq. 5.36-5.37), kept so that each
/// current region costs one DFT, one polar resampling (a map computed once per size) and one small
/// phase correlation.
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
  bool measure_plans_ = true;
  PhaseCorrelator lp_;
  cv::Size size_;
  cv::Mat hann_, emphasis_;
  cv::Mat map_x_, map_y_;              ///< the log-polar grid's sample points (the band only)
  cv::Mat standard_, half_, shifted_;  ///< per-call buffers
  double klog_ = 0;
  cv::Mat pending_;  ///< the reference region
  bool have_ref_ = false, ready_ = false;
};

/// Log-polar registration with a cached reference: its spectrum, its smoothed image and
/// gradients for the refinement, and a coarse phase correlator for the half-turn ambiguity.
class LogPolarEngine {
 public:
  LogPolarEngine(const LogPolarOptions& options, const PhaseCorrelationOptions& phase);
  ~LogPolarEngine();
  LogPolarEngine(LogPolarEngine&&) noexcept;
  LogPolarEngine& operator=(LogPolarEngine&&) noexcept;
  /// Throws std::invalid_argument on an empty image, an ROI outside it or under 32x32 px.
  void set_reference(const cv::Mat& reference, cv::Rect roi);
  Registration estimate(const cv::Mat& current);
  /// Rotation and scale alone from the magnitude spectra (region: CV_32F, the ROI's size).
  RotationScale rotation_scale(const cv::Mat& region);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// cv::BFMatcher(NORM_HAMMING).knnMatch(query, train, 2) for 8-bit binary descriptors (ORB's 32
/// bytes, AKAZE's 61).
std::vector<std::vector<cv::DMatch>> knn2_hamming(const cv::Mat& query, const cv::Mat& train);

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
