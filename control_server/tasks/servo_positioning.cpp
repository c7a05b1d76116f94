// Positioning tasks of the nanopositioning chain (thesis chapter 5): teach-by-showing of the
// desired image I* and the visual servoing loops that bring the stage back to it. The loop is
// one for both laws: a ServoLaw (Fourier 5.5 or photometric 5.4) turns an image into a
// displacement, the HoldPolicy keeps correcting after convergence until the error has settled.
#include <algorithm>
#include <cmath>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <string>

#include <fmt/format.h>
#include <Eigen/Dense>

#include "semservo/control/servo.hpp"
#include "servo_rig.hpp"

namespace semservo::tasks::servo {

using core::Errc;
using core::Error;

namespace {

// ------------------------------------------------------------------ teach

class TeachTask final : public RigTask {
 public:
  using RigTask::RigTask;

 private:
  core::Status run_on(TaskContext& ctx, ServoRig& rig) override {
    auto f = rig.fresh_frame();
    if (!f) return f.error();
    const auto verdict = servo_gate(ctx)(**f);
    if (!verdict.passed)
      return Error(Errc::failed_precondition, "I* refused by the quality gate: " + verdict.reason);
    ctx.save_frame("desired", **f, {{"role", "I*"}});
    const Vector2d v = rig.voltages();
    ctx.run_dir().write_json("desired.json", {{"frame_sequence", (*f)->header.sequence},
                                              {"x_v", v.x()},
                                              {"y_v", v.y()},
                                              {"pixel_size_nm", (*f)->header.pixel_size_nm},
                                              {"snr_db", verdict.snr_db}});
    ctx.result_metric("frame_sequence", static_cast<double>((*f)->header.sequence));
    ctx.result_metric("x_v", v.x());
    ctx.result_metric("y_v", v.y());
    ctx.result_metric("snr_db", verdict.snr_db);
    session_.set_desired({to_float(**f), (*f)->header.sequence, v, (*f)->header.pixel_size_nm});
    return {};
  }
};

// ------------------------------------------------------------------ servo loops

/// Notices a stage that accepts commands but does not move (a no-op actuator, a stage whose
/// amplifier lost its output, a platform stuck at an end stop). From a reference frame on, the
/// calibration predicts how far the commanded displacement should have moved the image
/// (|J * delta_d|); the measured image error should have changed by about as much. When the
/// prediction reaches `min_expected_px` and the measured change is under a quarter of it, the
/// loop is not moving the image and must stop instead of integrating towards a limit.
class ProgressWatch {
 public:
  ProgressWatch(const Eigen::Matrix2d& px_per_um, double min_expected_px)
      : J_(px_per_um), min_expected_px_(min_expected_px) {}

  /// A usable measurement: `error_px` is the image error vector now, `commanded_um` the
  /// displacement commanded before this frame was scanned. Returns a reason to stop, or empty.
  std::string tell(const Vector2d& error_px, const Vector2d& commanded_um, std::uint64_t sequence) {
    if (!has_ref_) {
      reset(error_px, commanded_um, sequence);
      return {};
    }
    const double expected = (J_ * (commanded_um - ref_d_)).norm();
    const double observed = (error_px - ref_e_).norm();
    if (expected >= min_expected_px_ && observed < 0.25 * expected) {
      return fmt::format(
          "the stage does not follow its commands: since frame {} they should have moved the image "
          "by {:.1f} px, it moved by {:.1f} px (no-op or stuck stage); motion stopped",
          ref_seq_, expected, observed);
    }
    if (observed >= 0.5 * expected)
      reset(error_px, commanded_um, sequence);  // it follows: start again
    return {};
  }

 private:
  void reset(const Vector2d& e, const Vector2d& d, std::uint64_t seq) {
    has_ref_ = true;
    ref_e_ = e;
    ref_d_ = d;
    ref_seq_ = seq;
  }
  Eigen::Matrix2d J_;
  double min_expected_px_;
  bool has_ref_ = false;
  Vector2d ref_e_ = Vector2d::Zero(), ref_d_ = Vector2d::Zero();
  std::uint64_t ref_seq_ = 0;
};

// ------------------------------------------------------------------ servo laws

/// A frame the law cannot use: what the progress report says, and why the run fails when the
/// loop has lost too many in a row.
struct Refusal {
  std::string message;
  std::string failure;
};

/// What a servo law makes of one image.
struct LawStep {
  std::optional<Refusal> refused;         ///< set when the frame is unusable
  Vector2d d_um = Vector2d::Zero();       ///< displacement to add (eq. 5.27)
  Vector2d error_vec = Vector2d::Zero();  ///< the image error as a vector (px), for the watch
  double error_px = NAN;                  ///< the estimated error the convergence judges
  double gain = NAN;                      ///< the gain applied
};

/// A visual servoing law from the current image I to the next displacement of the stage, with
/// I* and cVp fixed at construction. Its own metrics go into the frame's progress row.
class ServoLaw {
 public:
  virtual ~ServoLaw() = default;
  /// `cur` is I (CV_32F). An error ends the run.
  virtual core::Result<LawStep> step(const cv::Mat& cur,
                                     std::map<std::string, double>& metrics) = 0;
};

using LawFactory = std::function<core::Result<std::unique_ptr<ServoLaw>>(
    const cv::Mat& desired, const control::StageImageCalibration& calib, const Params& p)>;

/// Fourier-based servoing (thesis 5.5): the translation tau between I and I* by phase
/// correlation, an adaptive gain from gain_0 (at zero error) to gain_inf.
class FourierLaw final : public ServoLaw {
 public:
  FourierLaw(const cv::Mat& desired, const control::StageImageCalibration& calib, const Params& p)
      : servo_(calib, options(p)) {
    pc_.set_reference(desired);
  }

  core::Result<LawStep> step(const cv::Mat& cur, std::map<std::string, double>& metrics) override {
    LawStep s;
    const auto reg = pc_.estimate(cur);
    if (!reg.ok) {
      s.refused = Refusal{"registration refused the frame: " + reg.reason,
                          "lost the target: " + reg.reason};
      return s;
    }
    const auto st = servo_.step({reg.dx_px, reg.dy_px, 0.0}, 1.0);
    s.d_um = st.d_um;
    s.error_px = st.error_px;
    s.gain = st.lambda;
    s.error_vec = Vector2d(reg.dx_px, reg.dy_px);
    metrics["tau_x_px"] = reg.dx_px;
    metrics["tau_y_px"] = reg.dy_px;
    return s;
  }

 private:
  static control::FourierOptions options(const Params& p) {
    control::FourierOptions fo;
    fo.gain.lambda_0 = p.number("gain_0");
    fo.gain.lambda_inf = p.number("gain_inf");
    return fo;
  }
  vision::PhaseCorrelator pc_;
  control::FourierServo servo_;
};

/// Photometric servoing (thesis 5.4): all pixel intensities as the feature, a
/// Levenberg-Marquardt step with gain lambda.
class PhotometricLaw final : public ServoLaw {
 public:
  PhotometricLaw(const cv::Mat& desired, const control::StageImageCalibration& calib,
                 const Params& p)
      : J_(calib.px_per_um), servo_(desired, calib, options(p)) {}

  core::Result<LawStep> step(const cv::Mat& cur, std::map<std::string, double>& metrics) override {
    control::PhotometricStep st;
    try {
      st = servo_.step(cur);
    } catch (const std::exception& e) {
      return Error(Errc::failed_precondition, std::string("photometric step: ") + e.what());
    }
    LawStep s;
    s.d_um = st.d_um;
    s.error_px = st.error_px;
    s.gain = servo_.options().lambda;
    s.error_vec = J_ * st.d_um / std::max(s.gain, 1e-6);  // J times the full step
    metrics["cost"] = st.cost;
    metrics["level"] = st.level;
    metrics["sigma_px"] = st.sigma_px;
    return s;
  }

 private:
  static control::PhotometricOptions options(const Params& p) {
    control::PhotometricOptions po;
    po.lambda = p.number("gain");
    po.normalise = p.flag("normalise");
    return po;
  }
  Eigen::Matrix2d J_;
  control::PhotometricServo servo_;
};

core::Result<std::unique_ptr<ServoLaw>> make_fourier(const cv::Mat& desired,
                                                     const control::StageImageCalibration& calib,
                                                     const Params& p) {
  return std::unique_ptr<ServoLaw>(std::make_unique<FourierLaw>(desired, calib, p));
}

core::Result<std::unique_ptr<ServoLaw>> make_photometric(
    const cv::Mat& desired, const control::StageImageCalibration& calib, const Params& p) {
  try {
    return std::unique_ptr<ServoLaw>(std::make_unique<PhotometricLaw>(desired, calib, p));
  } catch (const std::exception& e) {
    return Error(Errc::failed_precondition, std::string("photometric feature: ") + e.what());
  }
}

// ------------------------------------------------------------------ settling hold

/// Settling after convergence (control::SettlingMonitor): the open-loop platform keeps creeping
/// after every move, so from the converging frame on the loop keeps correcting on every fresh
/// frame (each scanned after the previous move settled) until the error by image has stayed
/// below threshold_px for hold_ms of scan time. The frame that closes the window is measured
/// and not followed by a move: its error is the residual the run reports, and the run succeeds
/// only with it below threshold_px.
class HoldPolicy {
 public:
  HoldPolicy() = default;  ///< no hold: from_params() makes the real one
  static core::Result<HoldPolicy> from_params(const Params& p,
                                              const control::ConvergenceOptions& co) {
    HoldPolicy h;
    h.options_.threshold_px = co.threshold_px;
    h.options_.window_ns = p.integer("hold_ms") * 1'000'000;
    h.options_.max_ns = p.integer("max_hold_ms") * 1'000'000;
    h.max_lost_ = co.max_lost_frames;
    if (h.options_.max_ns < h.options_.window_ns) {
      return Error(Errc::invalid_argument,
                   fmt::format("max_hold_ms {} must not be below hold_ms {}",
                               p.integer("max_hold_ms"), p.integer("hold_ms")));
    }
    return h;
  }

  bool holding() const { return settling_.has_value(); }
  /// The loop converged on the frame with header `h`: hold from the end of its scan (and move).
  void start(const core::FrameHeader& h) {
    settling_.emplace(options_, h.scan_end_ns);
    ++moves_;
  }
  /// A measurement while holding. True: go on correcting (a move). False: the hold is over,
  /// settled (the residual) or given up (the message), and the stage stays.
  bool tell(const core::FrameHeader& h, double error_px, Progress& pr) {
    pr.metrics["holding"] = 1;
    const auto state = settling_->tell(h.scan_start_ns, h.scan_end_ns, error_px);
    if (state == control::SettlingState::holding) {
      ++moves_;  // closed loop while settling: every measurement is corrected
      return true;
    }
    if (state == control::SettlingState::settled)
      pr.metrics["residual_px"] = error_px;
    else
      pr.message = "not settled: " + settling_->reason();
    return false;
  }
  /// An unusable frame while holding: true when it is one too many in a row.
  bool lose_frame() { return ++lost_ > max_lost_; }
  void usable_frame() { lost_ = 0; }

  void report(TaskContext& ctx) const {
    if (!settling_) return;
    ctx.result_metric("hold_frames", settling_->frames());
    ctx.result_metric("hold_moves", moves_);
    ctx.result_metric("residual_px", settling_->residual_px());
    ctx.result_metric("residual_after_ms", settling_->residual_after_ms());
  }
  bool settled() const {
    return settling_ && settling_->state() == control::SettlingState::settled;
  }
  core::Error not_settled() const {
    return Error(
        Errc::failed_precondition,
        "not settled: " +
            (settling_ ? settling_->reason() : std::string("no settling measurement")) +
            fmt::format(
                " after {} correction(s); creep or drift moves the stage faster than the loop "
                "corrects it",
                moves_));
  }

 private:
  control::SettlingOptions options_;
  std::optional<control::SettlingMonitor> settling_;
  int max_lost_ = 0;
  int moves_ = 0, lost_ = 0;
};

// ------------------------------------------------------------------ the loop

/// The servo loop of one position-* run: a fresh frame, the quality gate, the law's step, the
/// convergence monitor or the hold, the move (eq. 5.27), a progress row.
class PositionLoop {
 public:
  PositionLoop(TaskContext& ctx, ServoRig& rig, ServoLaw& law,
               const control::StageImageCalibration& calib, const control::ConvergenceOptions& co,
               HoldPolicy hold)
      : ctx_(ctx),
        rig_(rig),
        law_(law),
        monitor_(co),
        hold_(std::move(hold)),
        gate_(servo_gate(ctx)),
        integ_(rig.predicted_um()),
        watch_(calib.px_per_um, std::max(3.0, 3 * co.threshold_px)) {}

  core::Status run() {
    while (monitor_.state() == control::ServoState::running || hold_.holding()) {
      auto f = rig_.fresh_frame();
      if (!f) {
        if (f.error().code == make_error_code(Errc::timeout)) {
          const bool holding = hold_.holding();
          if (lost_one_too_many()) {
            return Error(Errc::unavailable,
                         std::string(holding ? "lost frames while settling: " : "lost frames: ") +
                             f.error().message());
          }
          continue;
        }
        // Image server gone, stream frozen or cancelled: the stage stays where it is.
        return f.error();
      }
      bool done = false;
      if (auto st = on_frame(**f, done)) return st;
      if (done) break;
    }
    return finish();
  }

 private:
  bool lost_one_too_many() {
    if (hold_.holding()) return hold_.lose_frame();
    return monitor_.tell(0, false) == control::ServoState::failed;
  }

  /// A frame the loop cannot use: report it; true when the run must fail.
  bool skip_frame(Progress& pr, std::string message) {
    pr.message = std::move(message);
    pr.metrics["usable"] = 0;
    ctx_.progress(pr);
    return lost_one_too_many();
  }

  /// One fresh frame; an error ends the run, `done` the hold.
  core::Status on_frame(const core::Frame& f, bool& done) {
    last_seq_ = f.header.sequence;
    const auto verdict = gate_(f);
    Progress pr;
    pr.iteration = ++k_;
    pr.frame_sequence = last_seq_;
    pr.metrics["snr_db"] = verdict.snr_db;
    if (!verdict.passed) {
      if (skip_frame(pr, "quality gate: " + verdict.reason)) {
        return Error(Errc::failed_precondition,
                     "quality gate refused consecutive frames: " + verdict.reason);
      }
      return {};
    }
    auto step = law_.step(to_float(f), pr.metrics);
    if (!step) return step.error();
    if (step->refused) {
      if (skip_frame(pr, step->refused->message))
        return Error(Errc::failed_precondition, step->refused->failure);
      return {};
    }
    const double est = step->error_px;
    last_error_ = est;
    hold_.usable_frame();
    if (auto st = check_progress(*step, pr)) return st;
    pr.metrics["usable"] = 1;
    pr.metrics["error_px"] = est;
    pr.metrics["gain"] = step->gain;
    bool move = false;
    if (hold_.holding()) {
      move = hold_.tell(f.header, est, pr);
      done = !move;
    } else {
      const auto state = monitor_.tell(est);
      move = state == control::ServoState::running;
      if (state == control::ServoState::converged) {
        hold_.start(f.header);
        move = true;
      }
    }
    if (move) {
      if (auto st = move_by(step->d_um, pr)) return st;
    } else {
      pr.metrics["x_v"] = rig_.voltages()[0];
      pr.metrics["y_v"] = rig_.voltages()[1];
    }
    ctx_.progress(pr);
    return {};
  }

  /// Before the hold: a stage that does not follow its commands ends the run.
  core::Status check_progress(const LawStep& step, Progress& pr) {
    if (hold_.holding() || !std::isfinite(step.error_vec.x()) || !std::isfinite(step.error_vec.y()))
      return {};
    const auto stuck = watch_.tell(step.error_vec, integ_.displacement_um(), last_seq_);
    if (stuck.empty()) return {};
    pr.message = stuck;
    ctx_.progress(pr);
    ctx_.result_metric("iterations", monitor_.iterations());
    ctx_.result_metric("final_error_px", step.error_px);
    ctx_.result_metric("final_x_v", rig_.voltages()[0]);
    ctx_.result_metric("final_y_v", rig_.voltages()[1]);
    ctx_.result_info("state", "stage not moving");
    return Error(Errc::failed_precondition, stuck);
  }

  core::Status move_by(const Vector2d& d_um, Progress& pr) {
    const auto [lo_um, hi_um] = rig_.reachable_um();
    integ_.tell_displacement(d_um);  // eq. 5.27
    integ_.clamp(lo_um, hi_um);
    auto v = rig_.move_to_um(integ_.displacement_um());
    if (!v) return v.error();
    pr.metrics["x_v"] = (*v)[0];
    pr.metrics["y_v"] = (*v)[1];
    pr.metrics["d_x_um"] = d_um.x();
    pr.metrics["d_y_um"] = d_um.y();
    return {};
  }

  core::Status finish() {
    const bool converged = monitor_.state() == control::ServoState::converged;
    ctx_.result_metric("iterations", monitor_.iterations());
    ctx_.result_metric("final_error_px", last_error_);
    ctx_.result_metric("best_error_px", monitor_.best_error_px());
    ctx_.result_metric("final_x_v", rig_.voltages()[0]);
    ctx_.result_metric("final_y_v", rig_.voltages()[1]);
    ctx_.result_metric("last_frame_sequence", static_cast<double>(last_seq_));
    hold_.report(ctx_);
    if (converged && !hold_.settled()) {
      ctx_.result_info("state", "not settled");
      return hold_.not_settled();
    }
    ctx_.result_info("state", std::string(control::to_string(monitor_.state())));
    if (converged) return {};
    return Error(monitor_.state() == control::ServoState::diverged ? Errc::failed_precondition
                                                                   : Errc::timeout,
                 fmt::format("{}: {}", control::to_string(monitor_.state()), monitor_.reason()));
  }

  TaskContext& ctx_;
  ServoRig& rig_;
  ServoLaw& law_;
  control::ConvergenceMonitor monitor_;
  HoldPolicy hold_;
  const QualityGate gate_;
  control::DisplacementIntegrator integ_;
  ProgressWatch watch_;
  double last_error_ = NAN;
  std::uint32_t k_ = 0;
  std::uint64_t last_seq_ = 0;
};

control::ConvergenceOptions convergence_options(const Params& p) {
  control::ConvergenceOptions co;
  co.threshold_px = p.number("threshold_px");
  co.frames_below = static_cast<int>(p.integer("frames_below"));
  co.max_iterations = static_cast<int>(p.integer("max_iterations"));
  co.max_error_px = p.number("max_error_px");
  co.max_lost_frames = static_cast<int>(p.integer("max_lost_frames"));
  return co;
}

class PositionTask final : public Task {
 public:
  PositionTask(ServoSession& session, LawFactory make_law)
      : session_(session), make_law_(std::move(make_law)) {}

  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    const auto calib = session_.calibration();
    if (!calib)
      return Error(Errc::failed_precondition, "no stage calibration: run calibrate-stage first");
    const auto desired = session_.desired();
    if (!desired || desired->image.empty())
      return Error(Errc::failed_precondition, "no desired image: run teach first");
    ServoRig rig(ctx, session_);
    if (auto st = rig.open()) return st;
    // Optional start position (teach-by-showing: the stage returns to a start, then servos).
    if (std::isfinite(p.number("start_x_v")) || std::isfinite(p.number("start_y_v"))) {
      Vector2d s = rig.voltages();
      if (std::isfinite(p.number("start_x_v"))) s.x() = p.number("start_x_v");
      if (std::isfinite(p.number("start_y_v"))) s.y() = p.number("start_y_v");
      if (auto v = rig.set_v(s); !v) return v.error();
    }
    auto law = make_law_(desired->image, *calib, p);
    if (!law) return law.error();
    const auto co = convergence_options(p);
    ctx.plot({"servo_error",
              "estimated error",
              "iteration",
              {"error_px"},
              "iteration",
              "error (px)",
              {co.threshold_px}});
    ctx.plot({"servo_voltages",
              "commanded voltages",
              "iteration",
              {"x_v", "y_v"},
              "iteration",
              "voltage (V)",
              {}});
    auto hold = HoldPolicy::from_params(p, co);
    if (!hold) return hold.error();
    PositionLoop loop(ctx, rig, **law, *calib, co, std::move(*hold));
    return loop.run();
  }

 private:
  ServoSession& session_;
  LawFactory make_law_;
};

std::vector<ParamSpec> servo_params(double threshold_px) {
  return with_rig({
      number_param("threshold_px", threshold_px, 0.001, 100, "px",
                   "converged when the estimated error stays below this"),
      integer_param("frames_below", 2, 1, 100, "", "... for this many consecutive frames"),
      integer_param("max_iterations", 20, 1, 1000, "", "give up after this many measurements"),
      number_param("max_error_px", 400, 1, 1e6, "px", "diverged: estimated error above this"),
      integer_param("max_lost_frames", 2, 1, 100, "",
                    "fail after this many unusable frames in a row"),
      integer_param("hold_ms", 1000, 0, 600000, "ms",
                    "after converging, keep correcting until the error stays below threshold_px "
                    "for this much scan "
                    "time; the frame that ends it gives the residual"),
      integer_param("max_hold_ms", 10000, 0, 3600000, "ms",
                    "fail (not settled) when the error has not stayed below threshold_px for "
                    "hold_ms within this "
                    "much scan time of convergence"),
      number_param("start_x_v", kUnset, -20, 130, "V", "move x here before servoing (NaN: stay)"),
      number_param("start_y_v", kUnset, -20, 130, "V", "move y here before servoing (NaN: stay)"),
  });
}

}  // namespace

core::Status register_positioning_tasks(TaskRegistry& reg, ServoSession& session) {
  if (auto st = reg.add(servo_task_info(
          "teach", "record the desired image I* at the current stage position (teach by showing)",
          rig_params(), [&session] { return std::make_unique<TeachTask>(session); }))) {
    return st;
  }
  {
    auto params = servo_params(0.1);
    params.push_back(number_param("gain_0", 0.5, 0.01, 2, "", "adaptive gain at zero error"));
    params.push_back(
        number_param("gain_inf", 0.9, 0.01, 2, "", "adaptive gain far from the target"));
    if (auto st = reg.add(servo_task_info(
            "position-fourier", "servo the stage back to I* by phase correlation (thesis 5.5)",
            params,
            [&session] { return std::make_unique<PositionTask>(session, make_fourier); }))) {
      return st;
    }
  }
  auto params = servo_params(0.1);
  params.push_back(number_param("gain", 1.0, 0.01, 2, "", "Levenberg-Marquardt gain lambda"));
  params.push_back(flag_param(
      "normalise", true, "zero-mean unit-variance intensities (robust to brightness/contrast)"));
  return reg.add(servo_task_info(
      "position-photometric", "servo the stage back to I* using all pixel intensities (thesis 5.4)",
      params, [&session] { return std::make_unique<PositionTask>(session, make_photometric); }));
}

}  // namespace semservo::tasks::servo
