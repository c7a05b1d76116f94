#pragma once
/// Image registration for drift estimation (thesis section 3.4, eq. 3.17-3.24, and the Fourier
/// machinery of section 5.5.1, eq. 5.28-5.37). Pure functions and engines on cv::Mat, no I/O.
///
/// Sign convention (every method, tested):
///  - H maps reference pixel coordinates to current pixel coordinates, p_cur ~ H p_ref
///    (eq. 3.17); pixel centres are integers, x right, y down.
///  - dx_px, dy_px is the displacement of the current image's content relative to the
///    reference: current(x, y) = reference(x - dx, y - dy). For a general H it is the motion of
///    the centre c of the analysed region (the ROI, or the whole image): (dx, dy) = H(c) - c.
///  - rotation_deg is positive counter-clockwise on screen (as cv::getRotationMatrix2D), so a
///    pure rotation about c is H = [[cos t, sin t, .], [-sin t, cos t, .], [0, 0, 1]].
///  - scale is sqrt(det) of the upper-left 2x2 block of H.
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

/// Registration methods. Phase is the most accurate for translation and the default.
enum class RegistrationMethod { Phase, LogPolar, Orb, Akaze, Sift, FastBrief, Consensus };

/// Parses "phase", "logpolar", "orb", "akaze", "sift", "fast-brief", "consensus"; throws
/// std::invalid_argument naming the bad value.
RegistrationMethod parse_registration_method(std::string_view name);
std::string_view registration_method_name(RegistrationMethod method);
std::vector<std::string> registration_method_names();

/// What a registration found. When ok is false the geometry is identity and reason says why.
struct Registration {
  cv::Matx33d H = cv::Matx33d::eye();  ///< reference px -> current px
  double dx_px = 0;                    ///< content displacement, +x right
  double dy_px = 0;                    ///< content displacement, +y down
  double rotation_deg = 0;             ///< counter-clockwise on screen
  double scale = 1;
  double confidence = 0;  ///< method-specific: peak significance (phase) or inlier count
  bool ok = false;        ///< false = refused; the geometry must not be used
  std::string reason;     ///< why it was refused (empty when ok)
  std::string method;     ///< method name that produced it
  std::string note;       ///< e.g. why the default switched from phase correlation to log-polar
  int matches = 0;        ///< keypoint methods: ratio-test matches
  int inliers = 0;        ///< keypoint methods: RANSAC inliers
  double elapsed_ms = 0;  ///< wall time of the estimate
};

/// Fills dx/dy/rotation/scale from H, taking c as the centre of the analysed region.
void decompose_homography(Registration& r, cv::Point2d centre_px);

/// Phase correlation options (eq. 5.28-5.33 with the changes listed).
struct PhaseCorrelationOptions {
  /// Cross-power spectrum weighting: C = G F* / |G F*|^alpha. alpha = 1 is pure phase
  /// correlation (eq. 5.31); smaller values keep more of the signal's own weighting, which is
  /// more robust to noise. Brightness and contrast are removed before (zero mean, unit std).
  double whitening_alpha = 0.5;
  /// Border taper: fraction of width/height on each side tapered by a raised cosine (Tukey).
  /// 0.5 is a full Hann window.
  double taper_fraction = 0.125;
  /// Frequencies used for sub-pixel refinement, as a fraction of Nyquist (noise above it).
  double band_fraction = 0.45;
  /// ... and at most this many frequencies per axis and sign: on large frames the low band
  /// alone pins the peak, and the refinement cost stays bounded (2048x2048).
  int max_band_frequencies = 160;
  /// Sub-pixel grid of the upsampled DFT (Guizar-Sicairos et al. 2008): 1/upsample_factor px.
  int upsample_factor = 100;
  /// Refuse when the correlation peak is less than this many standard deviations above the
  /// mean of the correlation surface. Measured on 512x512 frames against a real reference: pure
  /// noise (white or blurred, 40 frames) peaks at 5.4 at most, as the maximum of ~2.6e5 Gaussian
  /// samples should; 10 dB gold-on-carbon frames give about 100, Artimagen's 15-18 dB frames 90.
  double min_peak_significance = 8.0;
  /// Refuse shifts larger than this fraction of the image size (wrap-around ambiguity).
  double max_shift_fraction = 0.45;
  /// FFTW_MEASURE plans (faster per frame, up to ~1 s to plan a new size once per process);
  /// false = FFTW_ESTIMATE. The first plan made for a size is the one every engine reuses.
  bool measure_plans = true;
};

/// The process-wide mutex that guards FFTW's (non-thread-safe) planner. Any code that creates
/// or destroys FFTW plans must hold it.
std::mutex& fftw_planner_mutex();

/// Phase correlation engine with sub-pixel refinement. Holds per-size buffers; the FFTW plans
/// are created once per size (under a process-wide mutex, FFTW's planner is not thread-safe)
/// and reused. Thread safety: one engine per thread; distinct engines may run concurrently.
class PhaseCorrelator {
 public:
  explicit PhaseCorrelator(PhaseCorrelationOptions options = {});
  ~PhaseCorrelator();
  PhaseCorrelator(PhaseCorrelator&&) noexcept;
  PhaseCorrelator& operator=(PhaseCorrelator&&) noexcept;

  /// Caches the reference spectrum, so estimate(current) costs one forward FFT per frame.
  /// roi empty = whole image. Throws std::invalid_argument on an empty image or a bad ROI.
  void set_reference(const cv::Mat& reference, cv::Rect roi = {});
  bool has_reference() const;

  /// Translation of current relative to the cached reference (same ROI rectangle in both).
  Registration estimate(const cv::Mat& current);
  /// One-shot form: reference and current (single channel, 8/16-bit or float, same size).
  Registration estimate(const cv::Mat& reference, const cv::Mat& current, cv::Rect roi = {});

  const PhaseCorrelationOptions& options() const { return options_; }

 private:
  struct Impl;
  PhaseCorrelationOptions options_;
  std::unique_ptr<Impl> impl_;
};

/// Keypoint registration options (thesis section 3.4.3).
struct KeypointOptions {
  int max_features = 500;
  int pyramid_levels = 3;            ///< ORB/FAST-BRIEF scale levels (drift barely changes scale)
  double ratio = 0.8;                ///< Lowe ratio test on the two nearest neighbours
  double ransac_threshold_px = 1.5;  ///< RANSAC inlier distance (thesis steps 1-5)
  int min_inliers = 12;              ///< refuse below this
  /// "homography" (thesis eq. 3.23, 8 degrees of freedom), "affine" or "similarity" (rotation,
  /// scale, translation). Similarity is the default: on 15-20 dB frames the extra degrees of
  /// freedom of a full homography absorb keypoint noise (0.2 deg, 0.5% scale errors measured on
  /// Artimagen), which the translation refinement cannot remove. H is 3x3 in every case.
  std::string model = "similarity";
  /// Sub-pixel correspondences: ORB/FAST corners are located to only about 0.6 px per axis on
  /// the simulator's 3-6 dB drift frames (pyramid quantisation and noise), which a full
  /// homography fitted on ~100 inliers turns into 0.2-0.4 px at the image centre. With this on,
  /// every ratio-test match is re-located in the current image by Lucas-Kanade (window
  /// subpixel_window_px, starting where the RANSAC model puts it), and the model is fitted again
  /// by RANSAC at subpixel_threshold_px with a Levenberg-Marquardt fit on all its inliers.
  /// Measured on those frames: residual 0.09-0.14 px per axis, centre error 0.03-0.06 px
  /// (docs/results/drift.md).
  bool subpixel = true;
  int subpixel_window_px = 31;
  double subpixel_threshold_px = 0.5;
  /// Sub-pixel refinement: warp current back with H (eq. 3.21), measure the residual motion by
  /// phase correlation in five blocks (quarter points and centre), fit it as a similarity R,
  /// H <- H * R.
  bool refine = true;
};

/// Log-polar Fourier registration options (thesis eq. 5.34-5.37).
struct LogPolarOptions {
  int angle_bins = 720;  ///< samples over 360 degrees of the log-polar magnitude
  double max_scale_change = 1.3;
  /// After the log-polar estimate, refine rotation (and, when the scale changed, the affine
  /// motion) and translation on the images themselves, by ECC's criterion (Evangelidis and
  /// Psarakis 2008: the residual after the best gain and offset) minimised by
  /// inverse-compositional Gauss-Newton on the cached reference's gradients. The half-turn
  /// ambiguity and the starting translation then come from a phase correlation at 1/4 (1/2 below
  /// 512 px) resolution; without refinement, from full resolution.
  bool refine_ecc = true;
};

/// Phase correlation assumes a pure translation: on a rotated pair it still finds a peak, well
/// above its refusal threshold, at a translation that is wrong. Before the phase method (and
/// consensus) trusts it, the guard estimates rotation and scale from the shifts of the four
/// quadrants (phase correlation of each; the log-polar Fourier magnitude, eq. 5.36-5.37, when a
/// quadrant finds no peak); above these limits the pair is registered by a rotation-capable
/// method instead, or refused with the angle.
///
/// The limits, measured on 12 gold-on-carbon pairs per point, reference 18 dB, current 15 dB,
/// translations within +-8 px (test_registration "[measure]"): at 512 px phase correlation's
/// translation error is at most 0.047 px at 0.1 deg and 0.097 px at 0.2 deg (0.051 px at 0.2 %
/// scale, 0.093 px at 0.35 %); at 256 px, 0.049 px at 0.1 deg, 0.121 px at 0.3 deg. The guard
/// reads no rotation within 0.002 deg at 512 px and 0.065 deg at 256 px (down to 3 dB; 0.002
/// deg on Artimagen's drift frames, 0.029 deg on the simulator's 256 px drift-compensation
/// frames), and reads small rotations low (512 px: 0.2 deg as at least 0.184; 256 px: 0.3 deg
/// as at least 0.18), so every 512 px pair at 0.2 deg (256 px: 0.3 deg) or more is caught and
/// no pure translation is. Scale: no change reads within 0.00003 (512 px) and 0.0006 (256 px);
/// 0.35 % reads at least 0.32 % (256 px: 0.22 %).
struct RotationGuardOptions {
  bool enabled = true;
  double max_rotation_deg = 0.1;    ///< largest rotation estimate phase correlation is trusted with
  double max_scale_change = 0.002;  ///< largest |scale - 1| estimate
  /// true: register such a pair by log-polar (rotation, scale, then translation); false: refuse.
  bool use_log_polar = true;
};

/// Consensus options: two methods must agree. Without rotation, phase correlation and ORB (on
/// translation); with rotation or scale detected, log-polar and ORB (on translation and rotation).
struct ConsensusOptions {
  double max_translation_disagreement_px = 0.5;
  double max_rotation_deg = 0.2;  ///< larger keypoint rotation = not a pure translation
  double max_rotation_disagreement_deg = 0.2;  ///< log-polar against ORB
};

/// All options, one struct per method.
struct RegistrationOptions {
  RegistrationMethod method = RegistrationMethod::Phase;
  cv::Rect roi{};  ///< empty = whole image; the same rectangle in reference and current
  PhaseCorrelationOptions phase;
  KeypointOptions keypoints;
  LogPolarOptions log_polar;
  ConsensusOptions consensus;
  RotationGuardOptions rotation_guard;
};

/// A reusable registration engine: set a reference once, then register each new frame. It keeps
/// the reference spectrum and keypoints, the FFT buffers and the detectors between calls.
/// Thread safety: one engine per thread.
class Registrar {
 public:
  explicit Registrar(RegistrationOptions options = {});
  ~Registrar();
  Registrar(Registrar&&) noexcept;
  Registrar& operator=(Registrar&&) noexcept;

  /// Throws std::invalid_argument on an empty image or an ROI outside the image.
  void set_reference(const cv::Mat& reference);
  bool has_reference() const;
  /// Registers current against the reference. Size must match the reference's (else throws).
  Registration register_frame(const cv::Mat& current);

  const RegistrationOptions& options() const { return options_; }

 private:
  struct Impl;
  RegistrationOptions options_;
  std::unique_ptr<Impl> impl_;
};

/// One-shot convenience: builds an engine, registers one pair.
Registration register_images(const cv::Mat& reference, const cv::Mat& current,
                             const RegistrationOptions& options = {});

/// Rotation and scale by log-polar resampling of the Fourier magnitude (eq. 5.36-5.37), then
/// translation by phase correlation, then optional ECC-criterion refinement. One-shot form of the
/// engine a Registrar keeps per reference (same result, tested).
Registration register_log_polar(const cv::Mat& reference, const cv::Mat& current, cv::Rect roi = {},
                                const LogPolarOptions& options = {},
                                const PhaseCorrelationOptions& phase = {});

}  // namespace semservo::vision
