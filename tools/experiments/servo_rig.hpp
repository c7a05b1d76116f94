#pragma once
// The nanopositioning rig of the servo experiments (thesis chapter 5): the simulated SEM with its
// piezo stage behind the real NV 40/3 driver, a pseudo-terminal and the fake amplifier; the
// hysteresis identification from images; teach by showing and one servo loop for any law.
// Shared by servo_experiments.cpp and visp_servo_experiment.cpp, so a law from another library
// runs on exactly the same plant, start poses, noise and seeds as semservo's.
#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <opencv2/core.hpp>

#include "semservo/control/hysteresis.hpp"
#include "semservo/control/servo.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::experiments {

using Eigen::Vector2d;

[[noreturn]] inline void servo_rig_die(const std::string& what) {
  fmt::print(stderr, "servo rig: {}\n", what);
  std::exit(1);
}

/// The simulated SEM with its piezo stage behind the NV 40/3 driver -> PTY -> fake amplifier.
class ServoRig {
 public:
  ServoRig(double magnification, double dwell_ns, std::uint64_t seed, double jitter_px_rms = 0) {
    sim::WorldConfig cfg;
    cfg.specimen = "microparts";
    cfg.drift = "none";  // accuracy is measured against the stage; drift would move the target
    cfg.seed = seed;
    cfg.magnification = magnification;
    cfg.artefacts.jitter_px_rms = jitter_px_rms;  // scan-line jitter (0 = none)
    world_ = std::make_shared<sim::World>(cfg);
    set_param("dwell_ns", dwell_ns);
    set_param("focus_step", std::round(world_->truth().best_focus_step));
    fake_ = std::make_unique<hw::FakeNv40>(std::make_shared<sim::SimPiezoPlant>(world_));
    if (auto st = fake_->start(); st) servo_rig_die(st.message());
    hw::Nv40Config nv;
    nv.axis_count = 2;
    stage_ =
        std::make_unique<hw::Nv40SerialStage>(hw::make_asio_serial_line(fake_->device_path()), nv);
    if (auto st = stage_->connect(); st) servo_rig_die(st.message());
    if (auto st = stage_->enable(); st) servo_rig_die(st.message());
  }
  ~ServoRig() {
    stage_.reset();
    fake_->stop();
  }
  ServoRig(const ServoRig&) = delete;
  ServoRig& operator=(const ServoRig&) = delete;

  void set_param(const char* name, double v) {
    if (auto st = world_->set_param(name, v); st) servo_rig_die(st.message());
  }
  /// Commands both axes through the driver; returns the voltages actually sent.
  Vector2d set_v(const Vector2d& v) {
    Vector2d out;
    for (int a = 0; a < 2; ++a) {
      auto r = stage_->set_voltage_v(a, v[a]);
      if (!r) servo_rig_die(r.error().message());
      out[a] = *r;
    }
    last_command_ns_ = world_->now_ns();
    world_->advance_time_s(kSettleNs * 2e-9);  // wait for the stage to settle before scanning
    return out;
  }
  /// A frame whose scan started after the last command settled (the stage settles in ms).
  cv::Mat frame() {
    for (int tries = 0; tries < 3; ++tries) {
      auto f = world_->acquire();
      if (!f) servo_rig_die(f.error().message());
      if (control::frame_is_fresh((*f)->header.scan_start_ns, last_command_ns_, kSettleNs)) {
        last_seq_ = (*f)->header.sequence;
        cv::Mat img;
        (*f)->image.convertTo(img, CV_32F);
        return img;
      }
    }
    servo_rig_die("no fresh frame after a stage command");
  }
  Vector2d truth_um() const {
    const auto t = world_->true_stage_um();
    return {t[0], t[1]};
  }
  double pixel_um() const { return world_->truth().pixel_size_nm * 1e-3; }
  double snr_db() const { return world_->truth().snr_db; }
  std::uint64_t last_seq() const { return last_seq_; }
  sim::World& world() { return *world_; }

 private:
  static constexpr std::int64_t kSettleNs = 5'000'000;
  std::shared_ptr<sim::World> world_;
  std::unique_ptr<hw::FakeNv40> fake_;
  std::unique_ptr<hw::Nv40SerialStage> stage_;
  std::int64_t last_command_ns_ = 0;
  std::uint64_t last_seq_ = 0;
};

/// Phase correlation between two frames (the registration the Fourier method uses).
inline Vector2d shift_px(vision::PhaseCorrelator& pc, const cv::Mat& cur) {
  const auto r = pc.estimate(cur);
  if (!r.ok) return {NAN, NAN};
  return {r.dx_px, r.dy_px};
}

// ------------------------------------------------------------------ hysteresis

struct AxisSweep {
  std::vector<double> v, d_image_um, d_true_um;
  cv::Mat ref;         ///< the sweep's first frame (its zero)
  Vector2d dir{1, 0};  ///< direction of the axis on screen
  double t0_um = 0;    ///< true stage position at the first frame (scoring only)
};

/// Sweeps one axis -19 -> 110 -> -19 V in `step_v` steps, measuring the displacement by phase
/// correlation against the first frame (the simulator's truth only plays the interferometer).
inline AxisSweep sweep_axis(ServoRig& rig, int axis, double step_v = 1.0) {
  AxisSweep s;
  rig.set_v({-19, -19});
  const cv::Mat ref = rig.frame();
  vision::PhaseCorrelator pc;
  pc.set_reference(ref);
  const Vector2d t0 = rig.truth_um();
  std::vector<Vector2d> shifts;
  for (double v : control::sweep_voltages(-19.0, 110.0, step_v)) {
    Vector2d cmd(-19, -19);
    cmd[axis] = v;
    rig.set_v(cmd);
    shifts.push_back(shift_px(pc, rig.frame()));
    s.v.push_back(v);
    s.d_true_um.push_back(rig.truth_um()[axis] - t0[axis]);
  }
  // Direction of this axis on screen: the shift at the top of the sweep.
  const auto top = static_cast<std::size_t>(std::max_element(s.v.begin(), s.v.end()) - s.v.begin());
  const Vector2d dir = shifts[top].normalized();
  for (const auto& sh : shifts) s.d_image_um.push_back(sh.dot(dir) * rig.pixel_um());
  s.ref = ref;
  s.dir = dir;
  s.t0_um = t0[axis];
  return s;
}

/// The Prandtl-Ishlinskii model of one axis fitted to its image-measured sweep.
inline control::HysteresisModel identify_pi(const AxisSweep& s, int operators = 32) {
  control::PiIdentificationOptions io;
  io.operators = operators;  // 2 V threshold spacing: small reversals (servo steps) need them fine
  return control::identify_prandtl_ishlinskii(s.v, s.d_image_um, io);
}

struct HysteresisResult {
  control::HysteresisModel model[2];
};

/// Both axes identified from images on the rig of the hysteresis section (300x, 1440 ns, seed
/// 11), without its report: what the servo runs need.
inline HysteresisResult identify_hysteresis(double step_v = 1.0, int operators = 32) {
  ServoRig rig(300, 1440, 11);
  HysteresisResult out;
  for (int axis = 0; axis < 2; ++axis)
    out.model[axis] = identify_pi(sweep_axis(rig, axis, step_v), operators);
  return out;
}

// ------------------------------------------------------------------ positioning

/// Per-axis compensators fed every voltage the rig commands, so the models track the history.
struct Positioner {
  ServoRig& rig;
  control::PiCompensator cx, cy;
  /// The world starts on the lower branch at -20 V (as after a long rest coming down).
  Positioner(ServoRig& r, const HysteresisResult& h) : rig(r), cx(h.model[0]), cy(h.model[1]) {
    rig.set_v({-19, -19});
    cx.reset(-19);
    cy.reset(-19);
  }
  Vector2d set_v(const Vector2d& v) {
    const Vector2d sent = rig.set_v(v);
    cx.observe_voltage(sent.x());
    cy.observe_voltage(sent.y());
    return sent;
  }
  Vector2d predicted_um() const { return {cx.predicted_um(), cy.predicted_um()}; }
  Vector2d move_to_um(const Vector2d& d) {
    const Vector2d v(cx.voltage_for_um(d.x()), cy.voltage_for_um(d.y()));
    return rig.set_v(v);
  }
};

inline control::StageImageCalibration calibrate(Positioner& pos, double step_um) {
  control::StageCalibrationPlan plan(step_um);
  const Vector2d d0 = pos.predicted_um();
  vision::PhaseCorrelator pc;
  pc.set_reference(pos.rig.frame());
  while (auto target = plan.next_target_um()) {
    pos.move_to_um(d0 + *target);
    plan.tell_shift_px(shift_px(pc, pos.rig.frame()));
  }
  pos.move_to_um(d0);
  return plan.result();
}

// ------------------------------------------------------------------ servo runs

struct Condition {
  std::string name;
  double mag, dwell_ns;
  Vector2d desired_v, start_v;
  bool unstable;
  double jitter_px_rms = 0;  ///< scan-line jitter of every frame
};

/// What teach by showing leaves: I*, the calibration cVp measured there, the truth at I*.
struct Taught {
  cv::Mat desired;
  control::StageImageCalibration calib;
  Vector2d p_star{NAN, NAN};     ///< true stage position during I*'s scan (scoring only)
  Vector2d d_star_um{NAN, NAN};  ///< the models' displacement at I*
  double snr_db = NAN;           ///< true SNR of I*
};

/// Teach by showing: go to the desired position, calibrate cVp there (mid-range, so the +- moves
/// stay inside the voltage limits), record I*. The stage stays at the desired position.
inline Taught teach(Positioner& pos, const Condition& c) {
  ServoRig& rig = pos.rig;
  pos.set_v(c.desired_v);
  Taught t;
  t.calib = calibrate(pos, c.mag >= 600 ? 2.0 : 5.0);
  rig.world().advance_time_s(10);  // the operator records I* once the platform has crept to rest
  const Vector2d before = rig.truth_um();
  t.desired = rig.frame();
  t.p_star = 0.5 * (before + rig.truth_um());  // the stage during I*'s scan
  t.d_star_um = pos.predicted_um();
  t.snr_db = rig.snr_db();
  return t;
}

/// One law's answer to one frame.
struct LawStep {
  bool usable = true;  ///< false: the law refused the frame (registration lost)
  std::string reason;
  Vector2d d_um = Vector2d::Zero();  ///< displacement to add this iteration
  double error_px = NAN;             ///< the law's own estimate of the remaining offset
  double gain = NAN;
  int level = -1;  ///< coarse-to-fine level, where the law has one
};

/// A visual servoing law as the loop sees it: a frame in, a displacement out.
class ServoLaw {
 public:
  virtual ~ServoLaw() = default;
  virtual LawStep step(const cv::Mat& current) = 0;
};

/// semservo's photometric law (thesis 5.4, control::PhotometricServo).
class PhotometricLaw final : public ServoLaw {
 public:
  PhotometricLaw(const Taught& t, control::PhotometricOptions options)
      : servo_(t.desired, t.calib, std::move(options)) {}
  LawStep step(const cv::Mat& current) override {
    const auto st = servo_.step(current);
    LawStep out;
    out.d_um = st.d_um;
    out.error_px = st.error_px;
    out.gain = servo_.options().lambda;
    out.level = servo_.level();
    return out;
  }

 private:
  control::PhotometricServo servo_;
};

/// semservo's Fourier law (thesis 5.5): phase correlation against I*, control::FourierServo.
class FourierLaw final : public ServoLaw {
 public:
  explicit FourierLaw(const Taught& t) : fourier_(t.calib) { pc_.set_reference(t.desired); }
  LawStep step(const cv::Mat& current) override {
    const auto reg = pc_.estimate(current);
    LawStep out;
    if (!reg.ok) {
      out.usable = false;
      out.reason = reg.reason;
      return out;
    }
    const auto st = fourier_.step({reg.dx_px, reg.dy_px, 0.0}, 1.0);
    out.d_um = st.d_um;
    out.error_px = st.error_px;
    out.gain = st.lambda;
    return out;
  }

 private:
  control::FourierServo fourier_;
  vision::PhaseCorrelator pc_;
};

struct RunResult {
  Vector2d err_um{NAN, NAN};
  double err_px = NAN;
  int iterations = 0;
  std::string state;
  double snr_db = NAN;             ///< true SNR of I*
  std::vector<double> est_error;   ///< per iteration (px)
  std::vector<double> true_error;  ///< per iteration (px)
  Vector2d start_px{NAN, NAN};     ///< true offset of the start from I*'s position (px)
  std::vector<double> cpu_ms;      ///< process CPU time of each law step (ms)
  std::vector<double> wall_ms;     ///< wall time of each law step (ms)
};

/// Process CPU time (s): every thread a library may start is counted.
inline double process_cpu_s() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

/// The servo loop from wherever the stage is now back to I*: each iteration takes one frame
/// scanned after the last move settled, asks the law, integrates (eq. 5.27) and moves through the
/// PI inverse. `log_prefix` starts each CSV row of `log` (condition, method, seed).
inline RunResult servo_loop(Positioner& pos, const Condition& c, const Taught& t, ServoLaw& law,
                            const control::ConvergenceOptions& co, std::ofstream& log,
                            const std::string& log_prefix) {
  ServoRig& rig = pos.rig;
  control::ConvergenceMonitor monitor(co);
  control::DisplacementIntegrator integ(pos.predicted_um());
  RunResult out;
  out.start_px = (rig.truth_um() - t.p_star) / rig.pixel_um();
  Vector2d last_mid_um = rig.truth_um();
  bool stopped = false;
  for (int k = 0; k < co.max_iterations && monitor.state() == control::ServoState::running; ++k) {
    if (c.unstable) {  // +-30 % brightness and contrast changes during the run
      rig.set_param("brightness", 50 + 15 * std::sin(1.1 * k + 0.5));
      rig.set_param("contrast", 50 + 15 * std::cos(0.8 * k));
    }
    const Vector2d scan_start_um = rig.truth_um();
    const cv::Mat cur = rig.frame();
    last_mid_um = 0.5 * (scan_start_um + rig.truth_um());  // where the stage was during the scan
    const double cpu0 = process_cpu_s();
    const auto wall0 = std::chrono::steady_clock::now();
    const LawStep st = law.step(cur);
    out.cpu_ms.push_back((process_cpu_s() - cpu0) * 1e3);
    out.wall_ms.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - wall0)
            .count());
    if (!st.usable) {
      monitor.tell(0, false);
      log << fmt::format("{},{},lost,,,,,{}\n", log_prefix, k, st.reason);
      continue;
    }
    if (std::getenv("SERVO_DEBUG"))
      fmt::print("  k {} est {:.3f} true {:.3f} level {} d {:.2f} {:.2f}\n", k, st.error_px,
                 ((rig.truth_um() - t.p_star) / rig.pixel_um()).norm(), st.level, st.d_um.x(),
                 st.d_um.y());
    if (monitor.tell(st.error_px) != control::ServoState::running &&
        monitor.state() != control::ServoState::failed) {
      out.est_error.push_back(st.error_px);
      stopped = true;
      break;  // converged or diverged: stop without moving
    }
    const Vector2d true_err = (rig.truth_um() - t.p_star) / rig.pixel_um();
    out.est_error.push_back(st.error_px);
    out.true_error.push_back(true_err.norm());
    const auto [lo_um, hi_um] = std::make_pair(Vector2d(pos.cx.peek_um(-20), pos.cy.peek_um(-20)),
                                               Vector2d(pos.cx.peek_um(130), pos.cy.peek_um(130)));
    integ.tell_displacement(st.d_um);  // eq. 5.27
    integ.clamp(lo_um, hi_um);
    const Vector2d v = pos.move_to_um(integ.displacement_um());
    log << fmt::format("{},{},{},{:.3f},{:.3f},{:.4f},{:.3f},{:.2f}\n", log_prefix, k,
                       rig.last_seq(), v.x(), v.y(), st.error_px, st.gain, rig.snr_db());
  }
  // Final position: where the stage was during the frame that ended the run, or after the last
  // move when the iteration budget ran out.
  Vector2d final_um = last_mid_um;
  if (!stopped) {
    rig.world().advance_time_s(0.01);
    final_um = rig.truth_um();
  }
  const Vector2d e_um = final_um - t.p_star;
  out.err_um = e_um.cwiseAbs();
  out.err_px = e_um.norm() / rig.pixel_um();
  out.iterations = monitor.iterations();
  out.state = std::string(control::to_string(monitor.state()));
  out.true_error.push_back(out.err_px);
  out.snr_db = t.snr_db;
  return out;
}

}  // namespace semservo::experiments
