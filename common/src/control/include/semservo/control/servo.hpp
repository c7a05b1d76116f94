#pragma once
/// Visual servoing laws for nanopositioning under the SEM (thesis 5.4 and 5.5), written as
/// ask/tell step functions with no I/O: a task feeds each fresh frame (or a measured motion) in
/// and gets back the displacement to command; it owns devices, timing and logging.
///
/// Conventions: image shifts are the displacement of the current image's content relative to
/// the desired one, current(x) = desired(x - s) (as semservo::vision::Registration). A stage
/// displacement d (um, platform frame) moves the content by J d px, J = px_per_um from the
/// stage-to-image calibration (cVp and the pixel size of eq. 5.44 in one matrix).
#include <Eigen/Dense>
#include <cmath>
#include <cstdint>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/control/hysteresis.hpp"

namespace semservo::control {

// ---------------------------------------------------------------- stage-to-image calibration

/// Image shift (px) per stage displacement (um): shift = px_per_um * d.
struct StageImageCalibration {
  Eigen::Matrix2d px_per_um = Eigen::Matrix2d::Identity();

  /// An ideal calibration from the pixel size and the angle of the stage x axis on screen.
  static StageImageCalibration from_pixel_size(double pixel_size_nm, double rotation_deg = 0.0,
                                               bool flip_y = false);
  Eigen::Vector2d image_px(const Eigen::Vector2d& stage_um) const { return px_per_um * stage_um; }
  /// Stage displacement that moves the content by `shift_px` (J^-1; cVp of eq. 5.25/5.43).
  Eigen::Vector2d stage_um(const Eigen::Vector2d& shift_px) const;
  /// Angle of the stage x axis on screen (deg, counter-clockwise positive with y down).
  double rotation_deg() const;
  /// Length of the image motion per um along each stage axis (px/um).
  double scale_px_per_um(int axis) const { return px_per_um.col(axis).norm(); }
};

/// Least-squares fit of J from small moves and the image shifts they produced (at least two
/// non-collinear moves). Throws std::invalid_argument otherwise.
StageImageCalibration calibrate_stage_to_image(std::span<const Eigen::Vector2d> moves_um,
                                               std::span<const Eigen::Vector2d> shifts_px);

/// Ask/tell plan for the calibration: +-step along x then +-step along y, returning to the
/// start each time so hysteresis cancels in the pairwise differences.
class StageCalibrationPlan {
 public:
  explicit StageCalibrationPlan(double step_um = 2.0);
  /// Next absolute displacement (relative to the start) to move to, or nullopt when done.
  std::optional<Eigen::Vector2d> next_target_um() const;
  /// The measured image shift (relative to the start image) at the target just reached.
  void tell_shift_px(const Eigen::Vector2d& shift_px);
  bool done() const { return index_ >= targets_.size(); }
  /// The fit; throws std::logic_error before done().
  StageImageCalibration result() const;

 private:
  std::vector<Eigen::Vector2d> targets_;
  std::vector<Eigen::Vector2d> shifts_;
  std::size_t index_ = 0;
};

// ---------------------------------------------------------------- photometric VS (5.4)

/// s = I (eq. 5.13) restricted to an inner region, optionally smoothed and normalised to zero
/// mean and unit variance so a brightness/contrast change leaves it unchanged (the thesis'
/// raw-intensity version fails there, 5.4.5), with its image gradient.
struct PhotometricFeature {
  Eigen::VectorXf s;      ///< N intensities (row-major over the region)
  Eigen::MatrixX2f grad;  ///< N x 2 gradients d s / d(x, y) in 1/px
  cv::Rect region;

  int downsample = 1;  ///< the region was sampled every `downsample` px (coarse levels)

  /// Smooths with blur_sigma_px (in full-resolution px), optionally samples every `downsample`
  /// px (area averaging) for speed at coarse levels; gradients stay in 1/full-resolution px.
  /// Throws std::invalid_argument for empty images or a border that leaves nothing.
  static PhotometricFeature from_image(const cv::Mat& image, int border_px, double blur_sigma_px,
                                       bool normalise, int downsample = 1);
};

enum class GradientSource { desired, current, mean };

struct PhotometricOptions {
  int border_px = 24;     ///< pixels ignored at each edge (content entering/leaving)
  bool normalise = true;  ///< zero-mean unit-variance intensities
  /// Coarse-to-fine smoothing levels (px). Each widens the basin of the cost (fig. 5.9); the
  /// law moves to the next finer level once the predicted error is below `advance_ratio` x the
  /// current sigma and the images correlate better than `min_correlation`. The last level is
  /// used to converge; coarse levels are computed on images sampled every sigma/3 px.
  std::vector<double> blur_sigmas_px = {32.0, 16.0, 8.0, 4.0, 2.0, 1.0};
  double advance_ratio = 0.5;
  double min_correlation = 0.3;
  /// Trust region: one step moves the image by at most this many sigmas of the current level
  /// (at least 2 px); the linearisation L_I holds only within about one sigma.
  double max_step_sigmas = 1.0;
  double lambda = 1.0;  ///< gain (per iteration)
  double mu = 0.01;     ///< Levenberg-Marquardt damping (eq. 5.25)
  GradientSource gradient = GradientSource::mean;
};

/// One photometric iteration's outputs.
struct PhotometricStep {
  Eigen::Vector2d d_um = Eigen::Vector2d::Zero();  ///< displacement to add this iteration
  double cost = 0;         ///< e^T e / N at the level used (eq. 5.15, normalised)
  double correlation = 0;  ///< 1 - cost / 2 for normalised features (1 = identical)
  /// Predicted remaining offset |J * Gauss-Newton step| (px); before the finest level it is at
  /// least that level's sigma, so a convergence test cannot fire on a coarse level.
  double error_px = 0;
  int level = 0;  ///< index into blur_sigmas_px
  double sigma_px = 0;
};

/// Photometric visual servoing with the Levenberg-Marquardt law (eq. 5.25) under parallel
/// projection: L_I = -grad(I) J (eq. 5.22 with 1/Z replaced by the pixel size in J).
/// Thread safety: none.
class PhotometricServo {
 public:
  PhotometricServo(const cv::Mat& desired, StageImageCalibration calibration,
                   PhotometricOptions options = {});
  /// Tell the current image, ask the displacement: d = -lambda (H + mu diag H)^-1 L^T e.
  PhotometricStep step(const cv::Mat& current);
  /// Cost of an image at a given level without stepping (cost surfaces, fig. 5.9).
  double cost(const cv::Mat& current, int level) const;
  const PhotometricOptions& options() const { return options_; }
  int level() const { return level_; }
  /// Sampling step used for a smoothing level (sigma / 3, at least 1).
  static int downsample_for(double sigma_px);

 private:
  StageImageCalibration calib_;
  PhotometricOptions options_;
  std::vector<PhotometricFeature> desired_;  ///< one per level
  int level_ = 0;
};

// ---------------------------------------------------------------- Fourier VS (5.5)

/// Adaptive gain lambda(|e|) = (l0 - linf) exp(-slope0 |e| / |l0 - linf|) + linf, going from
/// l0 at zero error to linf far away. ViSP's choice is l0 > linf (fast near convergence); the
/// default here is the other way round: a high gain covers large offsets in few frames, a lower
/// one near zero averages registration noise and tolerates the plant's gain error after a
/// reversal (piezo minor loops).
struct AdaptiveGain {
  double lambda_0 = 0.5;    ///< gain at zero error
  double lambda_inf = 0.9;  ///< gain at large error
  double slope_0 = 0.1;     ///< |d lambda / d|e|| at zero error (1/px)
  double operator()(double error_norm_px) const;
};

struct FourierOptions {
  AdaptiveGain gain;
  double max_step_um = 1e9;   ///< optional bound on one iteration's displacement
  double lambda_omega = 0.5;  ///< rotational gain (eq. 5.42), for stages that can rotate
};

/// The motion the registration measured: content shift of the current image relative to the
/// desired one (px) and rotation (deg, used only when the stage rotates).
struct MeasuredMotion {
  double dx_px = 0, dy_px = 0;
  double theta_deg = 0;
};

struct FourierStep {
  Eigen::Vector2d d_um = Eigen::Vector2d::Zero();  ///< displacement to add this iteration
  Eigen::Vector2d v_um_per_s = Eigen::Vector2d::Zero();
  double error_px = 0;  ///< |tau|
  double lambda = 0;
  /// Rotation to command about the optical axis (deg): -lambda_omega theta, since for a fixed
  /// axis u = z, L_omega u theta = u theta (eq. 5.41). Ignored by translation-only stages.
  double d_theta_deg = 0;
};

/// Fourier-based visual servoing (eq. 5.38-5.43): features s = (tau_x, tau_y) from phase
/// correlation, s* = 0, L_v = I, v = -lambda cVp L_v^-1 tau. Thread safety: none.
class FourierServo {
 public:
  explicit FourierServo(StageImageCalibration calibration, FourierOptions options = {});
  /// Tell the measured motion and the sampling time, ask the displacement for this iteration.
  FourierStep step(const MeasuredMotion& motion, double sampling_time_s = 1.0) const;
  /// The task function's norm (fig. 5.20): |e| = |tau| in px.
  static double error_px(const MeasuredMotion& motion);

 private:
  StageImageCalibration calib_;
  FourierOptions options_;
};

// ---------------------------------------------------------------- velocity -> voltage

/// Velocity to displacement (eq. 5.26, d = v_avg t with v_avg the mean of the previous and the
/// current velocity, or plain v t) and accumulation (eq. 5.27, d_new = d_cur + d_prev).
class DisplacementIntegrator {
 public:
  explicit DisplacementIntegrator(Eigen::Vector2d d0_um = Eigen::Vector2d::Zero(),
                                  bool average_velocities = false);
  /// Adds this iteration's velocity over t seconds; returns the new absolute displacement.
  Eigen::Vector2d tell_velocity(const Eigen::Vector2d& v_um_per_s, double t_s);
  /// Adds a displacement directly (laws that output displacements).
  Eigen::Vector2d tell_displacement(const Eigen::Vector2d& d_um);
  Eigen::Vector2d displacement_um() const { return d_; }
  /// Keeps the accumulated displacement inside the reachable box.
  void clamp(const Eigen::Vector2d& lo_um, const Eigen::Vector2d& hi_um);

 private:
  Eigen::Vector2d d_;
  Eigen::Vector2d v_prev_ = Eigen::Vector2d::Zero();
  bool average_;
};

/// Absolute platform displacement (x, y) -> amplifier voltages through one hysteresis inverse
/// per axis (eq. 5.9-5.12 or the PI compensator). Thread safety: none.
class StageVoltageMap {
 public:
  StageVoltageMap(PiCompensator x, PiCompensator y);
  /// Resets both compensators to the voltages the stage was driven down to.
  void reset(const Eigen::Vector2d& voltages_v);
  /// Displacement the models predict at the current state.
  Eigen::Vector2d predicted_um() const;
  Eigen::Vector2d voltages_for_um(const Eigen::Vector2d& d_um);
  /// Reachable displacement box per axis (model outputs at the input limits, from the state).
  std::pair<Eigen::Vector2d, Eigen::Vector2d> reachable_um() const;

 private:
  PiCompensator x_, y_;
};

// ---------------------------------------------------------------- convergence logic

enum class ServoState { running, converged, diverged, failed };
std::string_view to_string(ServoState s) noexcept;

struct ConvergenceOptions {
  double threshold_px = 0.1;  ///< error below this ...
  int frames_below = 2;       ///< ... for this many consecutive frames: converged
  int max_iterations = 20;
  double divergence_ratio = 3.0;  ///< error above ratio x the best seen ...
  int divergence_frames = 3;      ///< ... for this many consecutive frames: diverged
  double max_error_px = 1e9;      ///< any error above this: diverged (lost the target)
  int max_lost_frames = 2;        ///< consecutive unusable frames (lost, quality gate): failed
};

/// Stop logic shared by every servo task: tell it each iteration's error.
class ConvergenceMonitor {
 public:
  explicit ConvergenceMonitor(ConvergenceOptions options = {});
  /// `usable` false: the frame was lost, stale or refused by the quality gate (not counted as an
  /// iteration's measurement).
  ServoState tell(double error_px, bool usable = true);
  ServoState state() const { return state_; }
  const std::string& reason() const { return reason_; }
  int iterations() const { return iterations_; }
  double best_error_px() const { return best_; }

 private:
  ConvergenceOptions options_;
  ServoState state_ = ServoState::running;
  std::string reason_;
  int iterations_ = 0, below_ = 0, above_ = 0, lost_ = 0;
  double best_ = 1e300;
};

/// Settling after convergence. An open-loop piezo keeps creeping after every move, so a loop that
/// stopped on convergence would leave the stage creeping away from the target. The loop keeps
/// correcting every measurement while this says `holding`, until the error has stayed below the
/// threshold for a window of scan time: the first measurement on a frame scanned at least
/// `window_ns` after the window opened (at convergence, reopened by any error at or above the
/// threshold) and itself below the threshold is the residual (`settled`; no move after it). A
/// window not closed by a frame scanned within `max_ns` of convergence is `not_settled`.
struct SettlingOptions {
  double threshold_px = 0.1;
  std::int64_t window_ns = 1'000'000'000;
  std::int64_t max_ns = 10'000'000'000;
};

enum class SettlingState { holding, settled, not_settled };

class SettlingMonitor {
 public:
  /// `converged_ns`: scan end of the frame on which the loop converged.
  SettlingMonitor(SettlingOptions options, std::int64_t converged_ns);
  /// One measurement (a non-finite error counts as above the threshold).
  SettlingState tell(std::int64_t scan_start_ns, std::int64_t scan_end_ns, double error_px);
  SettlingState state() const { return state_; }
  /// The last measurement's error and its frame's scan start after convergence (ms).
  double residual_px() const { return residual_px_; }
  double residual_after_ms() const { return residual_after_ms_; }
  int frames() const { return frames_; }
  const std::string& reason() const { return reason_; }

 private:
  SettlingOptions options_;
  std::int64_t converged_ns_, window_ns_;
  SettlingState state_ = SettlingState::holding;
  double residual_px_ = NAN, residual_after_ms_ = NAN;
  int frames_ = 0;
  std::string reason_;
};

/// A frame may drive the loop only if its scan started after the last command settled.
inline bool frame_is_fresh(std::int64_t scan_start_ns, std::int64_t last_command_ns,
                           std::int64_t settle_ns) {
  return scan_start_ns >= last_command_ns + settle_ns;
}

}  // namespace semservo::control
