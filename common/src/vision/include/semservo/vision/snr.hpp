#pragma once
/// Single-image SNR estimators (thesis section 3.2, eq. 3.9-3.13, and better ones).
///
/// Every estimator splits the image variance into a noise part and a signal part and reports
/// snr_db = 20 log10(signal_std / noise_std), the definition of thesis eq. 3.13. Methods:
///  - "highpass" (default): white noise plus line-correlated noise. The 6th-order difference
///    across lines, [1 -6 15 -20 15 -6 1] along y (white-noise gain 924), passes noise that is
///    independent between lines whatever its correlation along them, and barely the smooth
///    signal. Each line of it is regressed on {1, s - mean s, s', s''}, s the line smoothed
///    across 7 lines (quadratic Savitzky-Golay, orthogonal to the difference): the variances
///    over lines of the coefficients, less their sampling variance and / 924, are the line
///    offset, line gain and scan-line jitter (px^2) variances (each 0 unless 4 sigma above its
///    sampling spread). Two differences along x of the regression's residual, the 6th
///    (Nyquist band) and (1 - z)^4 (1 + z) (near 0.3 cycles/px), where the blurred signal
///    barely passes, lose differently to noise correlated along x: their ratio gives the
///    lag-1 correlation rho of a first-order (detector bandwidth) filter, rho(t) = rho^t.
///    White part: the 2-D difference's mean square / (924 (924 + 2 sum a(t) rho^t)), a(t) the
///    difference's autocorrelation (the correction fades out below rho 0.04). noise variance =
///    white + line offset (variance of the rows' mean noise) + line gain x the rows' signal
///    variance; the jitter moves the signal and stays in it. Fills white_noise_std,
///    line_noise_fraction, scan_correlation (rho) and jitter_px. Needs a beam sigma of about
///    0.8 px or more (an undersampled frame has real signal at the Nyquist corner) and 24 x 24
///    px (smaller regions: white noise only). When the residual alone (the slow-scan estimate)
///    reads 3x the corrected 2-D one, or the correction cuts the 2-D gain below 1/3, the white
///    part is the slow-scan estimate and the method reads "highpass_slow_scan".
///  - "highpass_white": the white-noise estimator that was the default before: the mean square
///    of the separable 2-D 6th-order difference / 924^2 (row offsets and gains pass it as
///    signal). Needs a beam sigma of about 0.8 px or more: an undersampled image has real
///    signal at the Nyquist corner, which is read as noise. Guard: when the slow-scan estimate
///    below is more than 3x larger, it is used instead ("highpass_slow_scan").
///  - "highpass_slow_scan": the same difference along y (the slow-scan axis) only: right for
///    noise that is white between lines whatever its correlation along them, with more signal
///    leakage (about 0.3 grey levels squared on Artimagen's 1 px beam).
///  - "highpass_mad": the same filter with a robust scale (1.4826 MAD), for images with sparse
///    outliers; it assumes Gaussian noise, so it under-reads signal-dependent (Poisson) noise.
///  - "immerkaer": Immerkaer (1996), mean |Laplacian difference mask| * sqrt(pi/2) / 6.
///  - "acf_nn": Thong, Sim and Phang (2001): the noise-free autocorrelation peak is the lag-1
///    value (nearest neighbour), lags along the slow-scan axis (y). Kept for comparison: a 1 px
///    beam blur already makes it read the blur as noise (6 dB low on Artimagen). Their
///    first-order interpolation 2R(1) - R(2) is not offered: the blur bends the autocorrelation
///    down near lag 0, so it overshoots R(0) and read "no noise" (the 100 dB cap) on every
///    Artimagen image at 16 dB and above.
///  - "median": the thesis' method: median filter of size k as the noise-free estimate, the
///    difference as the noise, optional histogram equalisation first.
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
  // The noise's structure, estimated from the frame alone (default estimator; 0 otherwise):
  double white_noise_std = 0;      ///< the part independent from pixel to pixel (grey levels)
  double line_noise_fraction = 0;  ///< share of the noise variance in row stripes, 0..1
  double scan_correlation = 0;     ///< lag-1 correlation of the noise along the fast-scan axis x
  double jitter_px = 0;            ///< RMS line-start jitter along x seen in the frame (px)
};

struct SnrOptions {
  std::string method;     ///< empty = the most accurate estimator; "median" = the thesis
  int median_kernel = 5;  ///< thesis method: 3, 5, ..., 17
  bool equalize_histogram = false;
  cv::Rect roi{};  ///< empty = whole image
};

/// Reported when there is no noise to measure (noise_std == 0 with some signal).
inline constexpr double kSnrCapDb = 100.0;
/// Reported when there is no signal (signal_std == 0), e.g. a constant or pure-noise image.
inline constexpr double kSnrFloorDb = -40.0;

/// Name of the default (most accurate) estimator.
inline constexpr std::string_view kDefaultSnrMethod = "highpass";

/// Names accepted in SnrOptions::method.
std::vector<std::string> snr_method_names();

/// Estimates the SNR of one 8- or 16-bit image. Throws std::invalid_argument on bad options or
/// an empty image; a constant image gives a finite result (noise_std 0 is reported, snr_db is
/// capped), never NaN.
SnrEstimate estimate_snr(const cv::Mat& image, const SnrOptions& options = {});

/// Whether an image holds structure at all, judged against the noise floor the image itself
/// shows: the correlation of neighbouring scan lines (lag 1 along the slow-scan axis y, each
/// line's own mean removed so line-to-line brightness flicker does not count).
///
/// Noise is white from line to line (shot and detector noise, and any correlation a detector's
/// bandwidth puts along a line stays within it), so on a field without structure the sample
/// correlation r is centred on 0 with standard deviation 1/sqrt(N) over its N pixel pairs.
/// A specimen blurred by the probe (several pixels wide) correlates neighbouring lines:
/// r -> signal variance / total variance times the signal's own line-to-line correlation.
/// `sigma` = r sqrt(N) is how many standard deviations of a noise-only image r stands above 0:
/// independent of the specimen's contrast, the dwell and the absolute SNR; it grows with the
/// number of pixels (more pixels show fainter structure just as reliably).
struct StructureEstimate {
  double line_correlation = 0;  ///< r, -1..1 (0 for a constant image)
  double sigma = 0;             ///< r sqrt(N)
  double pairs = 0;             ///< N
};

/// Structure of an 8- or 16-bit image (or its `roi`); throws std::invalid_argument for an
/// empty image or a region under 8 x 8 pixels. A constant image gives r = 0, sigma = 0.
StructureEstimate estimate_structure(const cv::Mat& image, const cv::Rect& roi = {});

/// Fractions of pixels at the ends of the grey scale (0 and 255 or 65535): detector clipping
/// from a brightness or contrast set too far.
struct ClippedFraction {
  double black = 0, white = 0;
  double total() const { return black + white; }
};
ClippedFraction clipped_fraction(const cv::Mat& image, const cv::Rect& roi = {});

/// The thesis' median filter (eq. 3.11) of an 8- or 16-bit image, any odd k in 3..17, with
/// replicated borders. OpenCV handles 8-bit and k <= 5; 16-bit k >= 7 uses a sliding
/// two-level histogram.
cv::Mat median_filter(const cv::Mat& image, int k);

/// Histogram equalisation (thesis section 3.2.1, optional step) for 8- or 16-bit images.
cv::Mat equalize_histogram(const cv::Mat& image);

}  // namespace semservo::vision
