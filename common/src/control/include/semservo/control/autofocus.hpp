#pragma once
/// Autofocus laws (thesis section 4.1): pure ask/tell state machines with no I/O, so the same
/// law runs against an in-process simulator in tests and frame by frame inside a control-server
/// task. Protocol: `next()` says which focus step to set (or that the law is done); the caller
/// sets it, scans a frame that started after the step took effect, scores it, and calls
/// `observe(step, sharpness, snr_db)`. Sharpness values of one run must come from the same
/// sharpness function, ROI and scan mode. Thread safety: none; one law per run.
#include <functional>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace semservo::control {

enum class AutofocusMethod {
  visual_servo,  ///< the thesis' law with our safeguards (deadband, gain, clamp, compass search)
  search,        ///< the thesis' baseline: passes at steps 50, 20, 1 on four sub-regions
  bracket_fit,   ///< coarse bracket + peak-model fit, <= 15 frames (our method)
  thesis_servo,  ///< eq. 4.18-4.23 and algorithm 1 exactly as the thesis writes them
};
std::string_view to_string(AutofocusMethod m);
/// Parses "visual_servo"/"servo", "thesis_servo"/"thesis", "search", "bracket_fit"/"fit";
/// nullopt when unknown.
std::optional<AutofocusMethod> parse_autofocus_method(std::string_view name);

/// How the law wants the next frame scanned. `search` frames may use a reduced scan area and a
/// faster dwell (the caller decides how much), as long as every search frame of a run is
/// scanned the same way.
enum class ScanMode { normal, search };

enum class AutofocusStatus { running, converged, failed };
std::string_view to_string(AutofocusStatus s);

/// What the law asks for: while running, set `focus_step` and scan with `scan_mode`.
struct FocusProposal {
  AutofocusStatus status = AutofocusStatus::running;
  int focus_step = 0;
  ScanMode scan_mode = ScanMode::normal;
};

/// One scored frame.
struct FocusSample {
  int focus_step = 0;
  double sharpness = 0;
  double snr_db = 0;
};

/// Outcome of a run; `frames` counts observed frames.
struct AutofocusResult {
  AutofocusStatus status = AutofocusStatus::running;
  int focus_step = -1;  ///< best focus (on failure: the sharpest frame seen, or -1)
  double wd_mm = std::numeric_limits<double>::quiet_NaN();  ///< from the focus curve
  double confidence = 0;  ///< estimated probability that |focus_step - truth| <= 1 step
  double step_sigma = std::numeric_limits<double>::quiet_NaN();  ///< 1-sigma, focus steps
  int frames = 0;
  std::string reason;  ///< how the run stopped, or why it refused
};

/// Options every law shares.
struct AutofocusCommonOptions {
  int min_step = 573;  ///< searched range (default: where the focus curve is not flat)
  int max_step = 1218;
  /// Focus curve, step -> electronic WD in mm (core::FocusCurve::wd_mm). Needed by the
  /// visual-servo law's interaction L_z = -1/Z; the others only use it to report the WD.
  std::function<double(double)> wd_mm_of_step;
  /// Frames below this SNR hold no usable signal. A run whose every frame is below it refuses.
  double snr_floor_db = 0.0;
  int max_frames = 400;  ///< hard budget; each law may set a smaller one
};

/// Base of the three laws: history, budget, the SNR gate and the result.
class AutofocusLaw {
 public:
  explicit AutofocusLaw(AutofocusCommonOptions common);
  virtual ~AutofocusLaw() = default;
  virtual std::string_view name() const = 0;

  /// Next focus step to set and scan, or a final status (then result() is complete).
  FocusProposal next();
  /// The sharpness and SNR of a frame scanned at `focus_step` after that step took effect.
  /// Throws std::invalid_argument for a non-finite sharpness or a step outside [0, 4095].
  void observe(int focus_step, double sharpness, double snr_db);
  bool done() const { return result_.status != AutofocusStatus::running; }
  const AutofocusResult& result() const { return result_; }
  const std::vector<FocusSample>& history() const { return history_; }
  const AutofocusCommonOptions& common() const { return common_; }

 protected:
  virtual FocusProposal propose() = 0;
  virtual void on_observe(const FocusSample& s) = 0;
  /// Ends the run. Converged runs whose frames all fall below the SNR floor become a refusal.
  void finish(AutofocusStatus status, int step, double confidence, double step_sigma,
              std::string reason);
  /// Refuses when no frame so far reached the SNR floor; true when it did.
  bool refuse_if_no_signal();
  double max_snr_db() const;
  /// Index in history() of the sharpest frame (-1 if none).
  int best_sample() const;
  /// Confidence from how tightly the observed neighbours bracket `step` and how far the peak
  /// rises above the lowest score.
  double bracket_confidence(int step) const;
  int clamp_step(double step) const;
  double wd_mm(double step) const;

  AutofocusCommonOptions common_;
  std::vector<FocusSample> history_;
  AutofocusResult result_;

 private:
  bool proposed_ = false;
};

/// Thesis eq. 4.18-4.23, algorithm 1: F = F_c + lambda grad(S)/|grad(S)| + (dS/dZ) L_z with
/// lambda = alpha (S0/S)^2 when S0/S < 1 (else alpha) and L_z = -1/Z; stops when the secondary
/// task T2 = (dS/dZ) L_z drops below `stop_limit`.
struct VisualServoOptions {
  double alpha = 300;          ///< thesis tables 4.3-4.6 (400 in the validation runs)
  int start_step = -1;         ///< < 0: common.min_step (the thesis starts at F = 10)
  double stop_limit = -0.001;  ///< thesis value
  /// Safeguards beyond the thesis (0 turns each off):
  double direction_deadband = 0.005;       ///< |dS|/S below this keeps the previous direction
  double min_gain_to_stop = 1.1;           ///< stop only once S has risen to this times S0
  bool return_sharper_of_last_two = true;  ///< thesis returns the last frame's step
  /// When T2 stops the law with the sharper of its last two frames further than this from a
  /// visited neighbour on either side (the gain alpha (S0/S)^2 stays large where S0 is a good
  /// fraction of the peak, and the law stops a whole stride past it, or jumps onto one flank
  /// and stops after one step away), a compass search around that frame (half the last
  /// stride, at least 2 steps, halving when both sides are worse) runs down to this stride;
  /// its sharpest frame is the result. 0 stops where the thesis does.
  double refine_to_steps = 1;
  int max_frames = 200;
};

class VisualServoAutofocus final : public AutofocusLaw {
 public:
  VisualServoAutofocus(AutofocusCommonOptions common, VisualServoOptions options = {});
  std::string_view name() const override { return "visual_servo"; }
  /// Per-iteration trace for plots (figures 4.10, 4.11): gain lambda and secondary task T2.
  struct Trace {
    int focus_step;
    double sharpness, lambda, t2;
  };
  const std::vector<Trace>& trace() const { return trace_; }

 private:
  FocusProposal propose() override;
  void on_observe(const FocusSample& s) override;

  VisualServoOptions opt_;
  double s0_ = 0;
  int next_step_ = 0;
  int direction_ = +1;
  int boundary_hits_ = 0;
  void plan_refinement();
  bool refining_ = false;  ///< T2 stopped the law; compass search around the sharpest frame
  int refine_best_ = 0, refine_dir_ = 1, refine_tried_ = 0;
  double refine_best_s_ = 0, refine_h_ = 0, refine_t2_ = 0;
  std::vector<Trace> trace_;
};

/// Algorithm 1 of the thesis as written, none of VisualServoAutofocus' safeguards: S0 from the
/// frame at the start step, the next frame one step up (line 6), then per frame i
///   direction = sign((S_i - S_{i-1}) / (F_i - F_{i-1}))        (eq. 4.18; kept when 0)
///   lambda = alpha (S0/S_i)^2 if S0/S_i < 1, else alpha       (eq. 4.19)
///   T2 = ((S_i - S_{i-1}) / (Z_i - Z_{i-1})) (-1 / Z_i)       (eq. 4.21-4.22, L_z = -1/Z)
///   T2 < stop_limit: the result is F_prev, the step of frame i (lines 13-15)
///   else F_new = F_prev + lambda direction + T2, F_prev <- F_new (lines 12, 17)
/// F_prev is the listing's real-valued variable (at the first frame pair the start step, as
/// line 4 sets it); the step scanned is F_new rounded. No clamp on the stride, no minimum gain,
/// no deadband, no search around the stop. The only addition is what the hardware imposes: a
/// step outside the focus range is set at its end, and a law driven there (T2 is undefined
/// with no change of Z) fails, reporting the sharpest frame seen.
struct ThesisServoOptions {
  double alpha = 300;          ///< thesis tables 4.3-4.6 (400 in the validation runs)
  int start_step = -1;         ///< < 0: common.min_step (the thesis starts at F = 10)
  double stop_limit = -0.001;  ///< thesis value
  int max_frames = 200;
};

class ThesisServoAutofocus final : public AutofocusLaw {
 public:
  ThesisServoAutofocus(AutofocusCommonOptions common, ThesisServoOptions options = {});
  std::string_view name() const override { return "thesis_servo"; }
  using Trace = VisualServoAutofocus::Trace;
  const std::vector<Trace>& trace() const { return trace_; }

 private:
  FocusProposal propose() override;
  void on_observe(const FocusSample& s) override;

  ThesisServoOptions opt_;
  double s0_ = 0;
  double f_prev_ = 0;  ///< algorithm 1's F_prev
  int next_step_ = 0;
  int direction_ = +1;
  std::vector<Trace> trace_;
};

/// The thesis' search baseline: pass k scans its interval every step_k; the next interval is
/// the quarter holding the maximum, widened by step_k on both sides; the last pass's maximum is
/// the result.
struct SearchOptions {
  std::vector<int> steps{50, 20, 1};
  int sub_regions = 4;
};

class SearchAutofocus final : public AutofocusLaw {
 public:
  SearchAutofocus(AutofocusCommonOptions common, SearchOptions options = {});
  std::string_view name() const override { return "search"; }

 private:
  FocusProposal propose() override;
  void on_observe(const FocusSample& s) override;
  void plan_pass();

  SearchOptions opt_;
  std::size_t pass_ = 0;
  int lo_ = 0, hi_ = 0;
  std::vector<int> queue_;
  std::size_t queue_pos_ = 0;
  std::size_t pass_begin_ = 0;  ///< first history index of the current pass
};

/// Our method, in three stages with a stated frame budget:
///  1. coarse: `coarse_points` search-mode frames (reduced area, fast dwell) evenly over the
///     range, ends included. A flat or weak maximum (max < 1.05 x median) refines the grid
///     once with the midpoints; still flat -> refusal ("no signal" below the SNR floor, else
///     "no sharpness peak").
///  2. bracket: Gaussian interpolation of the coarse maximum and its neighbours gives the centre
///     c of a first normal-mode triple (c - d, c, c + d), d = a quarter of the coarse spacing;
///     the Gaussian (log-parabola) vertex through it, at most 1.5 d out, is the next centre.
///  3. symmetric pairs (c - h, c + h), h shrinking by `pair_shrink` down to `min_pair_spacing`
///     (32, 12, 5, 2 steps on the default range). After the first pair the centre is the peak
///     of a Lorentzian over the refinement frames; after the closer ones it is the centre of
///     symmetry of the refinement frames within 2.6 x the previous spacing (symmetric_peak():
///     the defocus blur depends on |1/WD - 1/WD*| only, so the score is mirror-symmetric in
///     1/WD whatever its shape: a cusp, a top flattened or dipped by clipping). A vertex of a
///     parabola or Gaussian is not: on the simulator's cusp-shaped curve it sat 1.1-1.6 steps
///     short of the truth.
/// A Lorentzian-plus-floor model of the coarse frames, S = b + a / (1 + ((F - F0)/w)^2) (the
/// variance of a texture under a Gaussian blur growing linearly with defocus), is kept for
/// reporting. Frame budget: `max_frames` (15; +coarse_points once the grid was refined); the
/// default schedule uses 6 + 3 + 3 x 2 = 15, plus up to `extra_frames` (two more pairs) when
/// the centre's sigma after the closest pair exceeds `extend_sigma` (about one run in seven on
/// the simulator's brightness, fast-scan and charging conditions).
struct BracketFitOptions {
  int coarse_points = 6;
  int max_frames = 15;
  double sharpness_rel_noise = 0.005;  ///< relative noise of one sharpness value (sigma floor)
  double min_peak_ratio = 1.02;        ///< refuse when max S < this times the lowest S
  bool search_scan = true;             ///< ask for search-mode (reduced area, fast) frames
  /// Fit the coarse model in working distance (blur grows with |WD - WD*|, symmetric there)
  /// when the focus curve is known; otherwise in focus steps.
  bool fit_in_wd = false;
  /// Take the centre of symmetry in 1/WD (where the blur is symmetric) when the focus curve is
  /// known; otherwise in steps.
  bool vertex_in_inverse_wd = true;
  int min_pair_spacing = 2;   ///< half-spacing of the last pair, steps
  double pair_shrink = 0.38;  ///< each pair's half-spacing over the previous one's
  /// Rounding of the symmetric peak model near its vertex, in steps.
  double peak_rounding = 1.0;
  /// Widest window (steps around the centre) the symmetric fit is used on; wider ones take
  /// a Lorentzian fit over the refinement frames.
  double symmetric_window = 35;
  /// Frames in the window from which the symmetric fit also fits a linear drift in time (a
  /// step scanned twice enables it from six).
  int drift_min_frames = 7;
  /// After the closest pair: when the centre's sigma exceeds this (steps) or no symmetric fit
  /// holds, scan another pair (half-spacing min_pair_spacing + 1) around the estimate...
  double extend_sigma = 0.7;
  /// ...within this many frames beyond max_frames (0: never).
  int extra_frames = 4;
};

class BracketFitAutofocus final : public AutofocusLaw {
 public:
  BracketFitAutofocus(AutofocusCommonOptions common, BracketFitOptions options = {});
  std::string_view name() const override { return "bracket_fit"; }

  /// The fitted peak model (valid after the coarse scan).
  struct PeakModel {
    double f0 = 0, w = 1, a = 0, b = 0;  ///< peak step, equivalent width in steps at the peak
    double x0 = 0, wx = 1;  ///< peak and width in the fitted variable (WD in mm, or steps)
    std::function<double(double)> x_of_step;  ///< empty: the model is fitted in steps
    double sigma_f0 = std::numeric_limits<double>::infinity();
    double rel_rms = 0;  ///< relative residual RMS of the fit
    bool ok = false;
    double operator()(double f) const;
  };
  const PeakModel& model() const { return model_; }
  /// Fits the model to samples (exposed for tests and offline analysis).
  /// With `x_of_step` (the focus curve) the Lorentzian is fitted in WD, where the blur is
  /// symmetric about the focal plane; without it, in focus steps.
  static PeakModel fit_peak_model(const std::vector<FocusSample>& samples, int min_step,
                                  int max_step, double rel_noise_floor,
                                  const std::function<double(double)>& x_of_step = {});

 private:
  FocusProposal propose() override;
  void on_observe(const FocusSample& s) override;
  bool observed(int step) const;
  double fine_sharpness(int step) const;  ///< best normal-mode score at a step, or -inf
  int best_fine() const;                  ///< history index of the sharpest refinement frame
  int budget() const;
  void evaluate();  ///< one decision on the coarse scan, the first triple or a pair
  void finish_fine(const std::string& why);
  /// Centre of symmetry of the refinement frames within `window` steps of `guess`, and its
  /// sigma, in steps. The defocus blur is a function of |1/WD - 1/WD*| alone, so whatever the
  /// curve's shape (a cusp, a flat or dipped top where bright pixels clip) it is mirror
  /// symmetric there. Model S = c0 + c1 sqrt(u^2 + e^2) + c2 u^2 (+ c3 t from seven frames:
  /// a slow drift such as charging), u = x - x0 in 1/WD mapped to steps, t = frame index,
  /// profiled over x0 between the second-lowest and second-highest frame. Empty when fewer
  /// than five frames lie in the window.
  std::optional<std::pair<double, double>> symmetric_peak(double guess, double window) const;

  ScanMode mode() const { return opt_.search_scan && !fine_ ? ScanMode::search : ScanMode::normal; }

  BracketFitOptions opt_;
  std::vector<int> coarse_;
  PeakModel model_;
  std::vector<int> pending_;
  double spacing_ = 0;          ///< coarse spacing, steps
  bool densified_ = false;      ///< coarse grid already refined once
  bool fine_ = false;           ///< refining in normal mode
  std::size_t fine_begin_ = 0;  ///< first history index of the refinement
  double centre_ = std::numeric_limits<double>::quiet_NaN();  ///< latest estimate, steps
  double sigma_ = std::numeric_limits<double>::quiet_NaN();
  int spacing_h_ = 0;      ///< half-spacing of the current triple or pair
  double window_ = 0;      ///< steps around the centre the next fit uses
  int pairs_ = 0;          ///< triples and pairs evaluated
  int extra_granted_ = 0;  ///< frames granted beyond max_frames for an uncertain centre
};

/// Builds a law with default method options.
std::unique_ptr<AutofocusLaw> make_autofocus_law(AutofocusMethod method,
                                                 AutofocusCommonOptions common);

/// Drives a law to the end with a probe that sets the focus step, scans a frame (in the given
/// mode) and returns its score. For tests, experiments and offline replays.
using FocusProbe = std::function<FocusSample(int focus_step, ScanMode mode)>;
AutofocusResult run_autofocus(AutofocusLaw& law, const FocusProbe& probe);

}  // namespace semservo::control
