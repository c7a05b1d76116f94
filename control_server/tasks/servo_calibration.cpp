// Calibration tasks of the nanopositioning chain (thesis chapter 5): the stage-to-image
// calibration cVp (calibrate-stage) and the hysteresis identification from images
// (identify-hysteresis). Both leave their result in the ServoSession for the servo loops.
#include <algorithm>
#include <cmath>
#include <optional>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "semservo/control/hysteresis.hpp"
#include "semservo/control/servo.hpp"
#include "servo_rig.hpp"

namespace semservo::tasks::servo {

using core::Errc;
using core::Error;

namespace {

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

// ------------------------------------------------------------------ calibrate-stage

class CalibrateStageTask final : public RigTask {
 public:
  using RigTask::RigTask;

 private:
  core::Status run_on(TaskContext& ctx, ServoRig& rig) override {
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
    session_.set_calibration(calib);
    return {};
  }
};

// ------------------------------------------------------------------ identify-hysteresis

class IdentifyHysteresisTask final : public RigTask {
 public:
  using RigTask::RigTask;

 private:
  core::Status run_on(TaskContext& ctx, ServoRig& rig) override {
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
    for (int a = 0; a < 2; ++a) {
      if (fitted[a]) session_.set_model(a, *fitted[a]);
    }
    return {};
  }
};

}  // namespace

core::Status register_calibration_tasks(TaskRegistry& reg, ServoSession& session) {
  if (auto st = reg.add(servo_task_info(
          "calibrate-stage",
          "small moves along each stage axis measured by phase correlation -> cVp (rotation, "
          "scale)",
          with_rig(
              {number_param("step_um", 2.0, 0.05, 50, "um", "move along each axis (+ and -)")}),
          [&session] { return std::make_unique<CalibrateStageTask>(session); }))) {
    return st;
  }
  return reg.add(servo_task_info(
      "identify-hysteresis",
      "voltage sweep per axis, displacement by registration -> thesis polynomials and a PI "
      "model",
      with_rig({number_param("lo_v", -19, -20, 130, "V", "sweep start and end"),
                number_param("hi_v", 110, -20, 130, "V", "sweep turning point"),
                number_param("step_v", 1, 0.1, 50, "V", "sweep step"),
                integer_param("operators", 32, 2, 200, "", "play operators of the PI model"),
                text_param("axes", "xy", {"xy", "x", "y"}, "axes to identify")}),
      [&session] { return std::make_unique<IdentifyHysteresisTask>(session); }));
}

}  // namespace semservo::tasks::servo
