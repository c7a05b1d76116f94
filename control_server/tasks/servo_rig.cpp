#include "servo_rig.hpp"

#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "semservo/tasks/builtin.hpp"

namespace semservo::tasks::servo {

using core::Errc;
using core::Error;

namespace {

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

FreshFrameGate::Options gate_options(const Params& p) {
  FreshFrameGate::Options o;
  o.settle = std::chrono::milliseconds(p.integer("settle_ms"));
  o.max_repeated = static_cast<std::uint64_t>(p.integer("max_repeated_frames"));
  return o;
}

}  // namespace

cv::Mat to_float(const core::Frame& f) {
  cv::Mat m;
  f.image.convertTo(m, CV_32F);
  return m;
}

ServoRig::ServoRig(TaskContext& ctx, const ServoSession& session)
    : ctx_(ctx),
      session_(session),
      fresh_(ctx.has_frames() ? &ctx.frames() : nullptr, gate_options(ctx.params())) {
  const auto& p = ctx.params();
  min_v_ = p.number("min_v");
  max_v_ = p.number("max_v");
  settle_ = std::chrono::milliseconds(p.integer("settle_ms"));
  timeout_ = std::chrono::milliseconds(p.integer("frame_timeout_ms"));
}

core::Status ServoRig::open() {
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
  for (int a = 0; a < 2; ++a) {
    const auto model = session_.model(a);
    comp_[a].emplace(model ? *model : linear_model(*stage_, a));
    comp_[a]->reset(v[a]);
    voltage_[a] = v[a];
    identified_[a] = model.has_value();
  }
  fresh_.mark_moved();
  return {};
}

core::Result<Vector2d> ServoRig::set_v(const Vector2d& v_in) {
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
        return Error(Errc::internal, fmt::format("stage axis {} reported {} V outside {}..{} V", a,
                                                 sent[a], min_v_, max_v_));
      }
      comp_[a]->observe_voltage(sent[a]);
      voltage_[a] = sent[a];
    }
  }
  fresh_.mark_moved();
  if (settle_.count() > 0 && ctx_.cancel().sleep_for(settle_)) return ctx_.check();
  return sent;
}

core::Result<Vector2d> ServoRig::move_to_um(const Vector2d& d_um) {
  Vector2d v;
  for (int a = 0; a < 2; ++a) {
    auto peek = *comp_[a];  // a copy: the real one advances with what is actually sent
    v[a] = peek.voltage_for_um(d_um[a]);
  }
  return set_v(v);
}

std::pair<Vector2d, Vector2d> ServoRig::reachable_um() const {
  return {Vector2d(comp_[0]->peek_um(min_v_), comp_[1]->peek_um(min_v_)),
          Vector2d(comp_[0]->peek_um(max_v_), comp_[1]->peek_um(max_v_))};
}

core::Result<core::FramePtr> ServoRig::fresh_frame() {
  bool stopped = false;  // the task's own cancel, returned as it is
  auto f = fresh_.next(
      timeout_,
      [&] {
        auto st = ctx_.check();
        stopped = static_cast<bool>(st);
        return st;
      },
      ctx_.cancel().token());
  if (f) {
    ctx_.count_frame_used();
    return f;
  }
  if (stopped) return f;
  if (fresh_.frozen()) {
    return Error(f.error().code, fmt::format("{}; motion stopped at ({:.2f}, {:.2f}) V",
                                             f.error().message(), voltage_[0], voltage_[1]));
  }
  if (f.error().code == make_error_code(Errc::timeout)) {
    return Error(Errc::timeout,
                 fmt::format("no frame from the image server within {} ms", timeout_.count()));
  }
  return Error(f.error().code, "image server: " + f.error().message());
}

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

std::vector<ParamSpec> with_rig(std::vector<ParamSpec> v) {
  for (auto& p : rig_params()) v.push_back(p);
  return v;
}

QualityGate servo_gate(TaskContext& ctx) {
  const double db = ctx.params().number("min_snr_db");
  if (std::isfinite(db)) return snr_gate(db, ctx.quality_criteria());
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

TaskInfo servo_task_info(std::string name, std::string description, std::vector<ParamSpec> params,
                         std::function<std::unique_ptr<Task>()> make) {
  TaskInfo t;
  t.name = std::move(name);
  t.description = std::move(description);
  t.moves_hardware = true;
  // The servo error is the image: a brightness or field change moves the stage.
  t.holds_imaging = true;
  t.params = std::move(params);
  t.make = std::move(make);
  return t;
}

}  // namespace semservo::tasks::servo
