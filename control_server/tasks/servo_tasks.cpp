// Nanopositioning tasks (thesis chapter 5): stage-to-image calibration (cVp), hysteresis
// identification from images, teach-by-showing of the desired image I*, and the photometric
// and Fourier visual servoing loops that bring the stage back to I*.
//
// The calibration, the hysteresis models and I* are kept in the control server between runs
// (and written into each run directory), so a session goes calibrate -> teach -> servo.
#include <algorithm>
#include <cmath>
#include <limits>
#include <mutex>
#include <optional>

#include <fmt/format.h>
#include <Eigen/Dense>
#include <opencv2/core.hpp>

#include "semservo/control/hysteresis.hpp"
#include "semservo/control/servo.hpp"
#include "semservo/hw/stage.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;
using Eigen::Vector2d;

namespace {

constexpr double kUnset = std::numeric_limits<double>::quiet_NaN();

// ------------------------------------------------------------------ state kept between runs

/// What one run leaves for the next. Thread safety: lock mu before any access.
struct ServoMemory {
  std::mutex mu;
  std::optional<control::StageImageCalibration> calibration;
  std::optional<control::HysteresisModel> model[2];
  cv::Mat desired;  ///< I*, CV_32F
  std::uint64_t desired_sequence = 0;
  Vector2d desired_v = Vector2d::Zero();
  double desired_pixel_nm = 0;
};

ServoMemory& memory() {
  static ServoMemory m;
  return m;
}

nlohmann::json model_json(const control::HysteresisModel& m) {
  return {{"u0_v", m.u0_v},
          {"bias_um", m.bias_um},
          {"thresholds_v", m.pi.thresholds()},
          {"weights", m.pi.weights()},
          {"c2", m.c2},
          {"c3", m.c3},
          {"k_per_um", m.k_per_um},
          {"u_min_v", m.u_min_v},
          {"u_max_v", m.u_max_v},
          {"start_from_above", m.start_from_above}};
}

nlohmann::json calibration_json(const control::StageImageCalibration& c) {
  const auto& J = c.px_per_um;
  return {{"px_per_um", {{J(0, 0), J(0, 1)}, {J(1, 0), J(1, 1)}}},
          {"rotation_deg", c.rotation_deg()},
          {"scale_x_px_per_um", c.scale_px_per_um(0)},
          {"scale_y_px_per_um", c.scale_px_per_um(1)}};
}

/// A linear stand-in for an axis with no identified model: the stage's nominal travel over the
/// amplifier's range (a single play operator of width 0).
control::HysteresisModel linear_model(const hw::PiezoStage& stage, int axis) {
  const auto lim = stage.limits_v(axis);
  const auto um = stage.limits_um(axis);
  double gain = (um.max_um - um.min_um) / (lim.max_v - lim.min_v);
  if (!(gain > 0) || !std::isfinite(gain)) gain = 100.0 / 150.0;
  control::HysteresisModel m;
  m.u0_v = lim.min_v;
  m.pi = control::PrandtlIshlinskii({0.0}, {gain});
  m.u_min_v = lim.min_v;
  m.u_max_v = lim.max_v;
  return m;
}

cv::Mat to_float(const core::Frame& f) {
  cv::Mat m;
  f.image.convertTo(m, CV_32F);
  return m;
}

// ------------------------------------------------------------------ stage access

/// The stage as the servo tasks drive it: two axes in volts, every command clamped to the
/// task's limits (the driver clamps again to its own), with per-axis hysteresis compensators
/// that follow every voltage sent, and fresh-frame bookkeeping: after a move only frames whose
/// scan started after the command (plus the settle time) are handed out.
class ServoRig {
 public:
  explicit ServoRig(TaskContext& ctx) : ctx_(ctx) {
    const auto& p = ctx.params();
    min_v_ = p.number("min_v");
    max_v_ = p.number("max_v");
    settle_ = std::chrono::milliseconds(p.integer("settle_ms"));
    timeout_ = std::chrono::milliseconds(p.integer("frame_timeout_ms"));
    max_repeated_ = static_cast<std::uint64_t>(p.integer("max_repeated_frames"));
  }

  core::Status open() {
    if (!ctx_.has_devices()) return Error(Errc::failed_precondition, "task holds no devices");
    stage_ = ctx_.devices().stage();
    if (!stage_)
      return Error(Errc::failed_precondition, "no stage configured ([devices] stage = \"nv40\")");
    if (!ctx_.has_frames()) return Error(Errc::failed_precondition, "no image server link");
    if (!(min_v_ < max_v_)) {
      return Error(Errc::invalid_argument,
                   fmt::format("min_v {} must be below max_v {}", min_v_, max_v_));
    }
    auto narrowed = narrow_to_stage_limits(*stage_, {0, 1}, min_v_, max_v_);
    if (!narrowed)
      return narrowed.error();
    else if (!narrowed->empty())
      ctx_.message(*narrowed);
    std::array<double, 3> v{};
    {
      auto lock = ctx_.devices().lock();
      auto r = stage_->measure_v();
      if (!r) return Error(r.error().code, "reading the stage voltages: " + r.error().message());
      v = *r;
    }
    ServoMemory& mem = memory();
    std::lock_guard lk(mem.mu);
    for (int a = 0; a < 2; ++a) {
      comp_[a].emplace(mem.model[a] ? *mem.model[a] : linear_model(*stage_, a));
      comp_[a]->reset(v[a]);
      voltage_[a] = v[a];
      identified_[a] = mem.model[a].has_value();
    }
    mark_moved();
    return {};
  }

  /// Sends both axis voltages (clamped); returns what was commanded.
  core::Result<Vector2d> set_v(const Vector2d& v_in) {
    Vector2d sent;
    {
      auto lock = ctx_.devices().lock();
      for (int a = 0; a < 2; ++a) {
        const double v = std::clamp(v_in[a], min_v_, max_v_);
        auto r = stage_->set_voltage_v(a, v);
        if (!r)
          return Error(r.error().code, fmt::format("stage axis {}: {}", a, r.error().message()));
        sent[a] = *r;
        if (sent[a] < min_v_ - 1e-9 || sent[a] > max_v_ + 1e-9) {
          return Error(Errc::internal, fmt::format("stage axis {} reported {} V outside {}..{} V",
                                                   a, sent[a], min_v_, max_v_));
        }
        comp_[a]->observe_voltage(sent[a]);
        voltage_[a] = sent[a];
      }
    }
    mark_moved();
    if (settle_.count() > 0 && ctx_.cancel().sleep_for(settle_)) return ctx_.check();
    return sent;
  }

  /// Moves to an absolute displacement in model micrometres through the hysteresis inverses.
  core::Result<Vector2d> move_to_um(const Vector2d& d_um) {
    Vector2d v;
    for (int a = 0; a < 2; ++a) {
      auto peek = *comp_[a];  // a copy: the real one advances with what is actually sent
      v[a] = peek.voltage_for_um(d_um[a]);
    }
    return set_v(v);
  }

  Vector2d predicted_um() const { return {comp_[0]->predicted_um(), comp_[1]->predicted_um()}; }
  std::pair<Vector2d, Vector2d> reachable_um() const {
    return {Vector2d(comp_[0]->peek_um(min_v_), comp_[1]->peek_um(min_v_)),
            Vector2d(comp_[0]->peek_um(max_v_), comp_[1]->peek_um(max_v_))};
  }
  Vector2d voltages() const { return voltage_; }
  bool identified(int axis) const { return identified_[axis]; }

  /// A frame scanned entirely after the last command settled (or after open()), within
  /// frame_timeout_ms. The wait ends at once on a cancel.
  ///
  /// Scan starts advance with sequence numbers in a live stream, so a frame newer than the one in
  /// progress at the move must have started its scan after the newest frame of that moment and
  /// after the last frame handed out. One that did not repeats an earlier scan (a frozen image
  /// stream, as the simulator's [[freeze]] makes): it is skipped and counted and does not extend
  /// the wait. max_repeated_frames repeats in a row, or any repeat and no fresh frame within
  /// frame_timeout_ms, end the wait with "frozen image stream" (unavailable, which every task
  /// returns at once: no further command); no frame at all ends it with a timeout.
  core::Result<core::FramePtr> fresh_frame() {
    const auto deadline = std::chrono::steady_clock::now() + timeout_;
    for (;;) {
      if (auto st = ctx_.check()) return st;
      if (repeated_ >= max_repeated_) return frozen(fmt::format("{} frames in a row", repeated_));
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline) {
        if (repeated_ > 0) {
          return frozen(
              fmt::format("no fresh frame within {} ms, {} frame(s)", timeout_.count(), repeated_));
        }
        return Error(Errc::timeout,
                     fmt::format("no frame from the image server within {} ms", timeout_.count()));
      }
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now) +
                        std::chrono::milliseconds(1);
      auto f = ctx_.frames().wait_frame(after_sequence_, 0, left, ctx_.cancel().token());
      if (!f) {
        if (f.error().code == make_error_code(Errc::timeout) || ctx_.cancelled()) continue;
        return Error(f.error().code, "image server: " + f.error().message());
      }
      const auto& fr = **f;
      if (fr.header.sequence <= after_sequence_) continue;
      after_sequence_ = fr.header.sequence;
      if (has_floor_ && fr.header.scan_start_ns <= floor_scan_start_ns_) {
        seen_sequence_ = std::max(seen_sequence_, fr.header.sequence);
        ++repeated_;
        continue;
      }
      has_floor_ = true;
      floor_sequence_ = fr.header.sequence;
      floor_scan_start_ns_ = fr.header.scan_start_ns;
      seen_sequence_ = std::max(seen_sequence_, fr.header.sequence);
      repeated_ = 0;
      ctx_.count_frame_used();
      return *f;
    }
  }

 private:
  /// The frame being scanned during the command is unusable: the next one whose sequence is past
  /// it is the first that can be fresh, and it must have started its scan after the newest frame
  /// of this moment (which started no earlier than the last frame handed out). That newest frame,
  /// if it is past the last one handed out and started no later, is a repeat already.
  void mark_moved() {
    auto latest = ctx_.frames().latest();
    after_sequence_ = latest ? latest->header.sequence + 1 : 0;
    if (!latest) return;
    if (latest->header.sequence > seen_sequence_) {
      seen_sequence_ = latest->header.sequence;
      if (has_floor_ && latest->header.scan_start_ns <= floor_scan_start_ns_) ++repeated_;
    }
    if (!has_floor_ || latest->header.scan_start_ns > floor_scan_start_ns_) {
      has_floor_ = true;
      floor_sequence_ = latest->header.sequence;
      floor_scan_start_ns_ = latest->header.scan_start_ns;
    }
  }

  core::Error frozen(const std::string& what) const {
    return Error(
        Errc::unavailable,
        fmt::format(
            "frozen image stream: {} after #{} repeated an earlier scan (none started after "
            "its scan at {} ns); motion stopped at ({:.2f}, {:.2f}) V",
            what, floor_sequence_, floor_scan_start_ns_, voltage_[0], voltage_[1]));
  }

  TaskContext& ctx_;
  hw::PiezoStage* stage_ = nullptr;
  std::optional<control::PiCompensator> comp_[2];
  Vector2d voltage_ = Vector2d::Zero();
  bool identified_[2] = {false, false};
  double min_v_ = -20, max_v_ = 130;
  std::chrono::milliseconds settle_{0}, timeout_{3000};
  std::uint64_t max_repeated_ = 5;
  std::uint64_t after_sequence_ = 0;  ///< frames up to this one are not fresh
  /// A fresh frame must have started its scan after floor_scan_start_ns_, the scan start of
  /// frame #floor_sequence_ (the last frame handed out or the newest at a move, whichever is
  /// later); has_floor_ is false until a frame was seen (a virtual-clock scan may start at 0).
  bool has_floor_ = false;
  std::uint64_t floor_sequence_ = 0;
  std::int64_t floor_scan_start_ns_ = 0;
  std::uint64_t seen_sequence_ = 0;  ///< newest frame already counted
  std::uint64_t repeated_ = 0;       ///< frames in a row that repeated an earlier scan
};

std::vector<ParamSpec> rig_params() {
  return {
      number_param("min_v", -20, -20, 130, "V", "lowest voltage this task may command"),
      number_param("max_v", 130, -20, 130, "V", "highest voltage this task may command"),
      integer_param("settle_ms", 20, 0, 10000, "ms",
                    "wait after each move before the next fresh frame"),
      integer_param("frame_timeout_ms", 3000, 100, 60000, "ms", "longest wait for a frame"),
      integer_param(
          "max_repeated_frames", 5, 1, 1000, "frames",
          "frames in a row repeating an earlier scan before the image stream is taken as frozen"),
      number_param(
          "min_snr_db", kUnset, -100, 100, "dB",
          "optional SNR floor on top of the structure criterion (NaN: the control server's gate)")};
}

/// The servo tasks' quality gate: the control server's ([quality] of its config) or, with
/// min_snr_db set, the default structure criterion plus that SNR floor.
QualityGate servo_gate(TaskContext& ctx) {
  const double db = ctx.params().number("min_snr_db");
  if (std::isfinite(db)) return snr_gate(db);
  return [&ctx](const core::Frame& f) { return ctx.quality(f); };
}

Vector2d registration_shift(vision::PhaseCorrelator& pc, const cv::Mat& cur, std::string* why) {
  const auto r = pc.estimate(cur);
  if (!r.ok) {
    if (why) *why = r.reason;
    return {NAN, NAN};
  }
  return {r.dx_px, r.dy_px};
}

// ------------------------------------------------------------------ calibrate-stage

class CalibrateStageTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    ServoRig rig(ctx);
    if (auto st = rig.open()) return st;
    const double step = ctx.params().number("step_um");
    auto ref = rig.fresh_frame();
    if (!ref) return ref.error();
    ctx.save_frame("reference", **ref);
    vision::PhaseCorrelator pc;
    pc.set_reference(to_float(**ref));
    control::StageCalibrationPlan plan(step);
    const Vector2d d0 = rig.predicted_um();
    ctx.plot({"calibration_shifts",
              "image shift per calibration move",
              "iteration",
              {"shift_x_px", "shift_y_px"},
              "move",
              "shift (px)",
              {}});
    std::uint32_t k = 0;
    while (auto target = plan.next_target_um()) {
      auto v = rig.move_to_um(d0 + *target);
      if (!v) return v.error();
      auto f = rig.fresh_frame();
      if (!f) return f.error();
      std::string why;
      const Vector2d s = registration_shift(pc, to_float(**f), &why);
      if (!std::isfinite(s.x())) {
        (void)rig.move_to_um(d0);
        return Error(Errc::failed_precondition,
                     fmt::format("registration refused the move to ({:.2f}, {:.2f}) um: {} (use a "
                                 "smaller step_um or a lower magnification)",
                                 target->x(), target->y(), why));
      }
      plan.tell_shift_px(s);
      Progress p;
      p.iteration = ++k;
      p.frame_sequence = (*f)->header.sequence;
      p.metrics = {{"target_x_um", target->x()},
                   {"target_y_um", target->y()},
                   {"x_v", (*v)[0]},
                   {"y_v", (*v)[1]},
                   {"shift_x_px", s.x()},
                   {"shift_y_px", s.y()}};
      ctx.progress(p);
    }
    if (auto v = rig.move_to_um(d0); !v) return v.error();
    control::StageImageCalibration calib;
    try {
      calib = plan.result();
    } catch (const std::exception& e) {
      return Error(Errc::failed_precondition, std::string("calibration fit: ") + e.what());
    }
    const double pixel_nm = (*ref)->header.pixel_size_nm;
    auto j = calibration_json(calib);
    j["step_um"] = step;
    j["pixel_size_nm"] = pixel_nm;
    j["hysteresis_model_identified"] = rig.identified(0) && rig.identified(1);
    if (auto st = ctx.run_dir().write_json("calibration.json", j)) return st;
    ctx.result_metric("rotation_deg", calib.rotation_deg());
    ctx.result_metric("scale_x_px_per_um", calib.scale_px_per_um(0));
    ctx.result_metric("scale_y_px_per_um", calib.scale_px_per_um(1));
    if (pixel_nm > 0) ctx.result_metric("nominal_px_per_um", 1000.0 / pixel_nm);
    std::lock_guard lk(memory().mu);
    memory().calibration = calib;
    return {};
  }
};

// ------------------------------------------------------------------ identify-hysteresis

class IdentifyHysteresisTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    ServoRig rig(ctx);
    if (auto st = rig.open()) return st;
    const auto& p = ctx.params();
    const double lo = p.number("lo_v"), hi = p.number("hi_v"), step = p.number("step_v");
    if (!(lo < hi))
      return Error(Errc::invalid_argument, fmt::format("lo_v {} must be below hi_v {}", lo, hi));
    const auto sweep = control::sweep_voltages(lo, hi, step);
    const std::string axes = p.text("axes");
    nlohmann::json out;
    ctx.plot({"hysteresis",
              "displacement measured from images during the sweep",
              "volts",
              {"displacement_um"},
              "voltage (V)",
              "displacement (um)",
              {}});
    std::uint32_t k = 0;
    const std::size_t total = sweep.size() * axes.size();
    std::optional<control::HysteresisModel> fitted[2];
    for (char ac : axes) {
      const int axis = ac == 'x' ? 0 : 1;
      if (auto v = rig.set_v({lo, lo}); !v) return v.error();
      auto ref = rig.fresh_frame();
      if (!ref) return ref.error();
      vision::PhaseCorrelator pc;
      pc.set_reference(to_float(**ref));
      const double pixel_um = (*ref)->header.pixel_size_nm * 1e-3;
      if (!(pixel_um > 0)) return Error(Errc::failed_precondition, "frames carry no pixel size");
      std::vector<double> vs;
      std::vector<Vector2d> shifts;
      for (double v : sweep) {
        Vector2d cmd(lo, lo);
        cmd[axis] = v;
        auto sent = rig.set_v(cmd);
        if (!sent) return sent.error();
        auto f = rig.fresh_frame();
        if (!f) return f.error();
        std::string why;
        const Vector2d s = registration_shift(pc, to_float(**f), &why);
        if (!std::isfinite(s.x())) {
          return Error(
              Errc::failed_precondition,
              fmt::format("axis {} at {:.1f} V: registration refused the frame ({}); lower "
                          "the magnification so the sweep stays within the field",
                          ac, v, why));
        }
        vs.push_back((*sent)[axis]);
        shifts.push_back(s);
        Progress pr;
        pr.iteration = ++k;
        pr.frame_sequence = (*f)->header.sequence;
        pr.fraction = static_cast<double>(k) / static_cast<double>(total);
        pr.metrics = {{"axis", axis},
                      {"volts", (*sent)[axis]},
                      {"shift_x_px", s.x()},
                      {"shift_y_px", s.y()},
                      {"displacement_um", s.norm() * pixel_um}};
        ctx.progress(pr);
      }
      // Direction of this axis on screen: the shift at the top of the sweep.
      const auto top =
          static_cast<std::size_t>(std::max_element(vs.begin(), vs.end()) - vs.begin());
      if (shifts[top].norm() < 1.0) {
        return Error(Errc::failed_precondition,
                     fmt::format("axis {}: the sweep moved the image by only {:.2f} px", ac,
                                 shifts[top].norm()));
      }
      const Vector2d dir = shifts[top].normalized();
      std::vector<double> d_um;
      for (const auto& s : shifts) d_um.push_back(s.dot(dir) * pixel_um);
      control::PiIdentificationOptions io;
      io.operators = static_cast<int>(p.integer("operators"));
      control::HysteresisModel model;
      control::AxisPolynomials poly;
      try {
        model = control::identify_prandtl_ishlinskii(vs, d_um, io);
        poly = control::fit_sweep_polynomials(vs, d_um);
      } catch (const std::exception& e) {
        return Error(Errc::failed_precondition, fmt::format("axis {}: fit: {}", ac, e.what()));
      }
      const auto pred = control::simulate(model, vs);
      const double loop = control::loop_width_fraction(vs, d_um);
      const double resid = control::max_error_fraction(pred, d_um, d_um);
      const double range =
          *std::max_element(d_um.begin(), d_um.end()) - *std::min_element(d_um.begin(), d_um.end());
      const std::string n(1, ac);
      ctx.result_metric(n + "_loop_width_pct", loop * 100);
      ctx.result_metric(n + "_pi_fit_residual_pct", resid * 100);
      ctx.result_metric(n + "_range_um", range);
      out[n] = {
          {"pi_model", model_json(model)},
          {"polynomials", {{"ascending", poly.ascending.a}, {"descending", poly.descending.a}}},
          {"loop_width_pct", loop * 100},
          {"pi_fit_residual_pct", resid * 100},
          {"range_um", range},
          {"sweep", {{"volts", vs}, {"displacement_um", d_um}}}};
      fitted[axis] = model;
    }
    if (auto v = rig.set_v({lo, lo}); !v) return v.error();
    if (auto st = ctx.run_dir().write_json("hysteresis.json", out)) return st;
    std::lock_guard lk(memory().mu);
    for (int a = 0; a < 2; ++a) {
      if (fitted[a]) memory().model[a] = fitted[a];
    }
    return {};
  }
};

// ------------------------------------------------------------------ teach

class TeachTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    ServoRig rig(ctx);
    if (auto st = rig.open()) return st;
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
    std::lock_guard lk(memory().mu);
    auto& m = memory();
    m.desired = to_float(**f);
    m.desired_sequence = (*f)->header.sequence;
    m.desired_v = v;
    m.desired_pixel_nm = (*f)->header.pixel_size_nm;
    return {};
  }
};

// ------------------------------------------------------------------ servo loops

enum class Method { fourier, photometric };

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

class PositionTask final : public Task {
 public:
  explicit PositionTask(Method m) : method_(m) {}

  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    control::StageImageCalibration calib;
    cv::Mat desired;
    {
      std::lock_guard lk(memory().mu);
      if (!memory().calibration)
        return Error(Errc::failed_precondition, "no stage calibration: run calibrate-stage first");
      if (memory().desired.empty())
        return Error(Errc::failed_precondition, "no desired image: run teach first");
      calib = *memory().calibration;
      desired = memory().desired.clone();
    }
    ServoRig rig(ctx);
    if (auto st = rig.open()) return st;
    // Optional start position (teach-by-showing: the stage returns to a start, then servos).
    if (std::isfinite(p.number("start_x_v")) || std::isfinite(p.number("start_y_v"))) {
      Vector2d s = rig.voltages();
      if (std::isfinite(p.number("start_x_v"))) s.x() = p.number("start_x_v");
      if (std::isfinite(p.number("start_y_v"))) s.y() = p.number("start_y_v");
      if (auto v = rig.set_v(s); !v) return v.error();
    }

    std::unique_ptr<control::PhotometricServo> photo;
    vision::PhaseCorrelator pc;
    control::FourierOptions fo;
    if (method_ == Method::photometric) {
      control::PhotometricOptions po;
      po.lambda = p.number("gain");
      po.normalise = p.flag("normalise");
      try {
        photo = std::make_unique<control::PhotometricServo>(desired, calib, po);
      } catch (const std::exception& e) {
        return Error(Errc::failed_precondition, std::string("photometric feature: ") + e.what());
      }
    } else {
      pc.set_reference(desired);
      fo.gain.lambda_0 = p.number("gain_0");
      fo.gain.lambda_inf = p.number("gain_inf");
    }
    control::FourierServo fourier(calib, fo);
    control::ConvergenceOptions co;
    co.threshold_px = p.number("threshold_px");
    co.frames_below = static_cast<int>(p.integer("frames_below"));
    co.max_iterations = static_cast<int>(p.integer("max_iterations"));
    co.max_error_px = p.number("max_error_px");
    co.max_lost_frames = static_cast<int>(p.integer("max_lost_frames"));
    control::ConvergenceMonitor monitor(co);
    const QualityGate gate = servo_gate(ctx);
    control::DisplacementIntegrator integ(rig.predicted_um());
    ProgressWatch watch(calib.px_per_um, std::max(3.0, 3 * co.threshold_px));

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
    double last_error = NAN;
    std::uint32_t k = 0;
    std::uint64_t last_seq = 0;
    // Settling after convergence (control::SettlingMonitor): the open-loop platform keeps creeping
    // after every move, so from the converging frame on the loop keeps correcting on every fresh
    // frame (each scanned after the previous move settled) until the error by image has stayed
    // below threshold_px for hold_ms of scan time. The frame that closes the window is measured
    // and not followed by a move: its error is the residual the run reports, and the run succeeds
    // only with it below threshold_px.
    control::SettlingOptions so;
    so.threshold_px = co.threshold_px;
    so.window_ns = p.integer("hold_ms") * 1'000'000;
    so.max_ns = p.integer("max_hold_ms") * 1'000'000;
    if (so.max_ns < so.window_ns) {
      return Error(Errc::invalid_argument,
                   fmt::format("max_hold_ms {} must not be below hold_ms {}",
                               p.integer("max_hold_ms"), p.integer("hold_ms")));
    }
    std::optional<control::SettlingMonitor> settling;
    bool holding = false;
    int hold_moves = 0, hold_lost = 0;
    // A frame the loop cannot use: report it, then go on or fail the run.
    auto skip_frame = [&](Progress& pr, std::string message) {
      pr.message = std::move(message);
      pr.metrics["usable"] = 0;
      ctx.progress(pr);
      if (holding) return ++hold_lost > co.max_lost_frames;
      return monitor.tell(0, false) == control::ServoState::failed;
    };
    while (monitor.state() == control::ServoState::running || holding) {
      auto f = rig.fresh_frame();
      if (!f) {
        if (f.error().code == make_error_code(Errc::timeout)) {
          if (holding ? ++hold_lost > co.max_lost_frames
                      : monitor.tell(0, false) == control::ServoState::failed) {
            return Error(Errc::unavailable,
                         std::string(holding ? "lost frames while settling: " : "lost frames: ") +
                             f.error().message());
          }
          continue;
        }
        return f
            .error();  // image server gone, stream frozen or cancelled: the stage stays where it is
      }
      last_seq = (*f)->header.sequence;
      const auto verdict = gate(**f);
      Progress pr;
      pr.iteration = ++k;
      pr.frame_sequence = last_seq;
      pr.metrics["snr_db"] = verdict.snr_db;
      if (!verdict.passed) {
        if (skip_frame(pr, "quality gate: " + verdict.reason)) {
          return Error(Errc::failed_precondition,
                       "quality gate refused consecutive frames: " + verdict.reason);
        }
        continue;
      }
      const cv::Mat cur = to_float(**f);
      Vector2d d_um;
      Vector2d error_vec = Vector2d::Zero();  // the image error as a vector (px), for the watch
      double est = NAN, gain = NAN;
      if (photo) {
        control::PhotometricStep st;
        try {
          st = photo->step(cur);
        } catch (const std::exception& e) {
          return Error(Errc::failed_precondition, std::string("photometric step: ") + e.what());
        }
        d_um = st.d_um;
        est = st.error_px;
        gain = photo->options().lambda;
        error_vec = calib.px_per_um * st.d_um / std::max(gain, 1e-6);  // J times the full step
        pr.metrics["cost"] = st.cost;
        pr.metrics["level"] = st.level;
        pr.metrics["sigma_px"] = st.sigma_px;
      } else {
        const auto reg = pc.estimate(cur);
        if (!reg.ok) {
          if (skip_frame(pr, "registration refused the frame: " + reg.reason)) {
            return Error(Errc::failed_precondition, "lost the target: " + reg.reason);
          }
          continue;
        }
        const auto st = fourier.step({reg.dx_px, reg.dy_px, 0.0}, 1.0);
        d_um = st.d_um;
        est = st.error_px;
        gain = st.lambda;
        pr.metrics["tau_x_px"] = reg.dx_px;
        pr.metrics["tau_y_px"] = reg.dy_px;
        error_vec = Vector2d(reg.dx_px, reg.dy_px);
      }
      last_error = est;
      hold_lost = 0;
      if (!holding && std::isfinite(error_vec.x()) && std::isfinite(error_vec.y())) {
        if (auto stuck = watch.tell(error_vec, integ.displacement_um(), last_seq); !stuck.empty()) {
          pr.message = stuck;
          ctx.progress(pr);
          ctx.result_metric("iterations", monitor.iterations());
          ctx.result_metric("final_error_px", est);
          ctx.result_metric("final_x_v", rig.voltages()[0]);
          ctx.result_metric("final_y_v", rig.voltages()[1]);
          ctx.result_info("state", "stage not moving");
          return Error(Errc::failed_precondition, stuck);
        }
      }
      pr.metrics["usable"] = 1;
      pr.metrics["error_px"] = est;
      pr.metrics["gain"] = gain;
      bool move = false;
      if (holding) {
        pr.metrics["holding"] = 1;
        const auto state =
            settling->tell((*f)->header.scan_start_ns, (*f)->header.scan_end_ns, est);
        if (state !=
            control::SettlingState::holding) {  // settled (the residual) or given up: no move
          if (state == control::SettlingState::settled)
            pr.metrics["residual_px"] = est;
          else
            pr.message = "not settled: " + settling->reason();
          pr.metrics["x_v"] = rig.voltages()[0];
          pr.metrics["y_v"] = rig.voltages()[1];
          ctx.progress(pr);
          break;
        }
        move = true;  // closed loop while settling: every measurement is corrected
        ++hold_moves;
      } else {
        const auto state = monitor.tell(est);
        move = state == control::ServoState::running;
        if (state == control::ServoState::converged) {
          holding = true;
          settling.emplace(so, (*f)->header.scan_end_ns);
          move = true;
          ++hold_moves;
        }
      }
      if (move) {
        const auto [lo_um, hi_um] = rig.reachable_um();
        integ.tell_displacement(d_um);  // eq. 5.27
        integ.clamp(lo_um, hi_um);
        auto v = rig.move_to_um(integ.displacement_um());
        if (!v) return v.error();
        pr.metrics["x_v"] = (*v)[0];
        pr.metrics["y_v"] = (*v)[1];
        pr.metrics["d_x_um"] = d_um.x();
        pr.metrics["d_y_um"] = d_um.y();
      } else {
        pr.metrics["x_v"] = rig.voltages()[0];
        pr.metrics["y_v"] = rig.voltages()[1];
      }
      ctx.progress(pr);
    }
    const bool converged = monitor.state() == control::ServoState::converged;
    ctx.result_metric("iterations", monitor.iterations());
    ctx.result_metric("final_error_px", last_error);
    ctx.result_metric("best_error_px", monitor.best_error_px());
    ctx.result_metric("final_x_v", rig.voltages()[0]);
    ctx.result_metric("final_y_v", rig.voltages()[1]);
    ctx.result_metric("last_frame_sequence", static_cast<double>(last_seq));
    if (settling) {
      ctx.result_metric("hold_frames", settling->frames());
      ctx.result_metric("hold_moves", hold_moves);
      ctx.result_metric("residual_px", settling->residual_px());
      ctx.result_metric("residual_after_ms", settling->residual_after_ms());
    }
    if (converged && (!settling || settling->state() != control::SettlingState::settled)) {
      ctx.result_info("state", "not settled");
      return Error(
          Errc::failed_precondition,
          "not settled: " +
              (settling ? settling->reason() : std::string("no settling measurement")) +
              fmt::format(
                  " after {} correction(s); creep or drift moves the stage faster than the loop "
                  "corrects it",
                  hold_moves));
    }
    ctx.result_info("state", std::string(control::to_string(monitor.state())));
    if (converged) return {};
    return Error(monitor.state() == control::ServoState::diverged ? Errc::failed_precondition
                                                                  : Errc::timeout,
                 fmt::format("{}: {}", control::to_string(monitor.state()), monitor.reason()));
  }

 private:
  Method method_;
};

std::vector<ParamSpec> with_rig(std::vector<ParamSpec> v) {
  for (auto& p : rig_params()) v.push_back(p);
  return v;
}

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

TaskInfo info(std::string name, std::string description, std::vector<ParamSpec> params,
              std::function<std::unique_ptr<Task>()> make) {
  TaskInfo t;
  t.name = std::move(name);
  t.description = std::move(description);
  t.moves_hardware = true;
  t.holds_imaging =
      true;  // the servo error is the image: a brightness or field change moves the stage
  t.params = std::move(params);
  t.make = std::move(make);
  return t;
}

}  // namespace

core::Status register_servo_tasks(TaskRegistry& reg) {
  if (auto st = reg.add(info("calibrate-stage",
                             "small moves along each stage axis measured by phase correlation -> "
                             "cVp (rotation, scale)",
                             with_rig({number_param("step_um", 2.0, 0.05, 50, "um",
                                                    "move along each axis (+ and -)")}),
                             [] { return std::make_unique<CalibrateStageTask>(); }))) {
    return st;
  }
  if (auto st = reg.add(info(
          "identify-hysteresis",
          "voltage sweep per axis, displacement by registration -> thesis polynomials and a PI "
          "model",
          with_rig({number_param("lo_v", -19, -20, 130, "V", "sweep start and end"),
                    number_param("hi_v", 110, -20, 130, "V", "sweep turning point"),
                    number_param("step_v", 1, 0.1, 50, "V", "sweep step"),
                    integer_param("operators", 32, 2, 200, "", "play operators of the PI model"),
                    text_param("axes", "xy", {"xy", "x", "y"}, "axes to identify")}),
          [] { return std::make_unique<IdentifyHysteresisTask>(); }))) {
    return st;
  }
  if (auto st = reg.add(info(
          "teach", "record the desired image I* at the current stage position (teach by showing)",
          rig_params(), [] { return std::make_unique<TeachTask>(); }))) {
    return st;
  }
  {
    auto params = servo_params(0.1);
    params.push_back(number_param("gain_0", 0.5, 0.01, 2, "", "adaptive gain at zero error"));
    params.push_back(
        number_param("gain_inf", 0.9, 0.01, 2, "", "adaptive gain far from the target"));
    if (auto st = reg.add(
            info("position-fourier", "servo the stage back to I* by phase correlation (thesis 5.5)",
                 params, [] { return std::make_unique<PositionTask>(Method::fourier); }))) {
      return st;
    }
  }
  auto params = servo_params(0.1);
  params.push_back(number_param("gain", 1.0, 0.01, 2, "", "Levenberg-Marquardt gain lambda"));
  params.push_back(flag_param(
      "normalise", true, "zero-mean unit-variance intensities (robust to brightness/contrast)"));
  return reg.add(info("position-photometric",
                      "servo the stage back to I* using all pixel intensities (thesis 5.4)", params,
                      [] { return std::make_unique<PositionTask>(Method::photometric); }));
}

}  // namespace semservo::tasks
