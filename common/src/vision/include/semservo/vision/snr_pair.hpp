#pragma once
/// Two-frame SNR (Frank and Al-Ali 1975): two frames of the same field share the signal and have
/// independent noise, so their correlation coefficient rho is signal variance over total
/// variance, and SNR = rho / (1 - rho) in power. This is the measurement a user can make on a
/// real microscope (two consecutive frames), the reference the single-image estimators are
/// checked against. Pure functions on cv::Mat, no I/O.
///
/// The second frame is registered onto the first (phase correlation, sub-pixel translation),
/// moved by that shift with an all-pass Fourier phase shift (an interpolating warp would low-pass
/// its noise and bias the SNR up), and both are cropped to their common valid area.
#include <string>

#include <opencv2/core.hpp>

#include "semservo/vision/registration.hpp"

namespace semservo::vision {

struct SnrPairOptions {
  /// Registration of B onto A by phase correlation, with its refusal threshold (peak
  /// significance). Whitening alpha 0 (plain cross-correlation, the matched filter for white
  /// noise): measured on the simulator's 384 px pairs at -5 dB, it registers within 0.1 px
  /// where the default 0.5 is off by 0.3-0.5 px.
  PhaseCorrelationOptions phase{0.0};
  /// On smooth or periodic structure the plain cross-correlation peak is broad and can miss
  /// the significance threshold; the pair is then registered again with this whitening (the
  /// registration's default), before it is refused. Negative = no second try.
  double fallback_whitening_alpha = 0.5;
  /// Off by default: consecutive frames of one field do not rotate, and below 0 dB the guard
  /// read 0.08-0.22 deg from the quadrants (1-3 deg from its log-polar fallback) on unrotated
  /// simulator pairs and refused them. When enabled, a rotated
  /// pair is refused (the method needs a pure translation), never registered by log-polar.
  RotationGuardOptions rotation_guard{false, 0.1, 0.002, false};
  /// Pixels dropped inside the valid overlap on every side: the shift's periodic extension
  /// (mirrored frame) meets the image there.
  int margin_px = 8;
  /// Refuse when the valid overlap is less than this fraction of the frame's area.
  double min_overlap_fraction = 0.25;
};

/// What the two-frame method found. When ok is false the numbers are 0 and reason says why.
struct SnrPairEstimate {
  double rho = 0;               ///< correlation coefficient of A and the shifted B over the overlap
  double snr_db = 0;            ///< 10 log10(rho / (1 - rho)); capped to kSnrFloorDb..kSnrCapDb
  double noise_std = 0;         ///< sqrt(var(A - B') / 2): one frame's noise (grey levels)
  double signal_std = 0;        ///< sqrt(cov(A, B')): the common part (grey levels)
  double dx_px = 0;             ///< B's content displacement relative to A, +x right (registration)
  double dy_px = 0;             ///< ... +y down; B(x, y) = A(x - dx, y - dy)
  double confidence = 0;        ///< registration's peak significance (0 when the shift was given)
  cv::Rect overlap;             ///< the area compared, in A's pixel coordinates
  double overlap_fraction = 0;  ///< overlap area / frame area
  bool ok = false;
  std::string reason;  ///< why the pair was refused (empty when ok)
};

/// Registers b onto a and measures the two-frame SNR. a and b: single channel, both 8-bit or
/// both 16-bit, same size (at least 32 x 32); throws std::invalid_argument naming what is
/// wrong. A pair that does not register confidently, is rotated, or overlaps too little is
/// refused (ok false, reason set).
SnrPairEstimate estimate_snr_pair(const cv::Mat& a, const cv::Mat& b,
                                  const SnrPairOptions& options = {});

/// The same with a known shift of b relative to a (no registration): b(x, y) = a(x - dx, y -
/// dy). Throws as estimate_snr_pair; refuses a shift that leaves too little overlap.
SnrPairEstimate snr_of_shifted_pair(const cv::Mat& a, const cv::Mat& b, cv::Point2d shift_px,
                                    const SnrPairOptions& options = {});

/// out(x, y) = in(x + fx, y + fy) for a fractional shift (|f| <= 0.5 px): an all-pass Fourier
/// phase shift of the mirrored image (so the periodic extension is continuous and white noise
/// keeps its variance). in: single channel, any depth; out: CV_64F, same size.
cv::Mat fractional_shift(const cv::Mat& in, double fx, double fy);

}  // namespace semservo::vision
