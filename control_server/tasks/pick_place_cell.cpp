// The handling cell as pick-and-place drives it: every command, frame and force reading of the
// run goes through here, so the safety rules (fresh frames after each move, device health on
// every frame, the force limit on every reading) hold in one place.
#include <algorithm>
#include <cmath>
#include <fstream>

#include <fmt/format.h>
#include <opencv2/imgproc.hpp>

#include "pick_place.hpp"
#include "semservo/hw/gripper.hpp"
#include "semservo/hw/manipulator.hpp"
#include "semservo/hw/stage.hpp"
#include "semservo/io/image_file.hpp"

namespace semservo::tasks::handling {

using core::Errc;
using core::Error;

namespace {

constexpr std::chrono::milliseconds kFrameTimeout{5000};
/// Frames in a row repeating an earlier scan before the stream counts as frozen. No command is
/// sent while waiting, so motion stops at the first repeated frame; three tell a freeze from the
/// one frame a move can leave in flight.
constexpr std::uint64_t kMaxRepeated = 3;
constexpr int kGateRetries = 3;
/// How far the jaws open when a force reading is over the limit.
constexpr double kBackOffUm = 1.0;

FreshFrameGate::Options gate_options() {
  FreshFrameGate::Options o;
  o.max_repeated = kMaxRepeated;
  return o;
}

}  // namespace

const char* phase_name(Phase p) {
  switch (p) {
    case Phase::locate:
      return "locate";
    case Phase::align:
      return "align";
    case Phase::approach:
      return "approach";
    case Phase::grasp:
      return "grasp";
    case Phase::carry:
      return "carry";
    case Phase::release:
      return "release";
    case Phase::verify:
      return "verify";
  }
  return "?";
}

PickPlaceParams PickPlaceParams::from(const Params& p) {
  PickPlaceParams r;
  r.target_dx_um = p.number("target_dx_um");
  r.target_dy_um = p.number("target_dy_um");
  r.target_rotation_deg = p.number("target_rotation_deg");
  r.part_roi = p.text("part_roi");
  r.part_template = p.text("part_template");
  r.part_size_um = p.number("part_size_um");
  r.grip_force_un = p.number("grip_force_un");
  r.max_force_un = p.number("max_force_un");
  r.approach_margin_um = p.number("approach_margin_um");
  r.lift_um = p.number("lift_um");
  r.release_strategy = p.text("release_strategy");
  r.min_snr_db = p.number("min_snr_db");
  return r;
}

Vector2d Scene::rel_px() const {
  if (!tips || !part) return {kNaN, kNaN};
  return {part->centre_px.x - tips->centre_px.x, part->centre_px.y - tips->centre_px.y};
}

Cell::Cell(TaskContext& ctx, PickPlaceParams p)
    : ctx_(ctx),
      p_(std::move(p)),
      fresh_(ctx.has_frames() ? &ctx.frames() : nullptr, gate_options()) {
  if (std::isfinite(p_.min_snr_db))
    gate_ = snr_gate(p_.min_snr_db, ctx.quality_criteria());
  else
    gate_ = [&ctx](const core::Frame& f) { return ctx.quality(f); };
}

core::Status Cell::open() {
  if (!ctx_.has_frames()) return fail("no image server link");
  if (!ctx_.has_devices()) return fail("the task holds no devices");
  auto& d = ctx_.devices();
  stage_ = d.stage();
  manip_ = d.manipulator();
  gripper_ = d.gripper();
  if (!stage_ || !manip_ || !gripper_) {
    return fail(fmt::format("needs a stage, a manipulator and a gripper (missing:{}{}{})",
                            stage_ ? "" : " stage", manip_ ? "" : " manipulator",
                            gripper_ ? "" : " gripper"));
  }
  if (!(p_.grip_force_un < p_.max_force_un))
    return fail(fmt::format("grip_force_un {} must be below max_force_un {}", p_.grip_force_un,
                            p_.max_force_un));
  auto lock = d.lock();
  auto v = stage_->measure_v();
  if (!v) return fail("stage: " + v.error().message());
  stage_v_ = {(*v)[0], (*v)[1]};
  opening_um_ = gripper_->commanded_opening_um();
  fresh_.mark_moved();
  return {};
}

core::Status Cell::health() {
  auto lock = ctx_.devices().lock();
  if (auto c = manip_->counters(); !c)
    return fail("manipulator: " + c.error().message() + "; motion stopped");
  lock.unlock();
  if (auto f = force(); !f) return f.error();
  return {};
}

core::Result<core::FramePtr> Cell::fresh_frame() {
  std::string why;
  for (int k = 0; k < kGateRetries; ++k) {
    bool stopped = false;
    auto f = fresh_.next(
        kFrameTimeout,
        [&] {
          auto st = ctx_.check();
          stopped = static_cast<bool>(st);
          return st;
        },
        ctx_.cancel().token());
    if (!f) {
      if (stopped) return f.error();
      return fail(fmt::format("{}; motion stopped (gripper holds at {:.2f} um)",
                              f.error().message(), opening_um_));
    }
    ctx_.count_frame_used();
    if (t0_ns_ < 0) t0_ns_ = (*f)->header.scan_start_ns;
    last_frame_ = *f;
    if (auto st = health()) return st;
    const QualityVerdict q = gate_(**f);
    if (q.passed) return f;
    why = q.reason;
  }
  return fail(fmt::format("{} frames in a row failed the quality gate ({}); motion stopped",
                          kGateRetries, why));
}

double Cell::elapsed_sim_s() const {
  if (!last_frame_ || t0_ns_ < 0) return 0;
  return (last_frame_->header.scan_end_ns - t0_ns_) * 1e-9;
}

core::Status Cell::stage_v(const Vector2d& v) {
  {
    auto lock = ctx_.devices().lock();
    for (int a = 0; a < 2; ++a) {
      auto r = stage_->set_voltage_v(a, v[a]);
      if (!r) return fail(fmt::format("stage axis {}: {}; motion stopped", a, r.error().message()));
      stage_v_[a] = *r;
    }
  }
  fresh_.mark_moved();
  return {};
}

std::pair<double, double> Cell::stage_range_v(int axis) const {
  const auto l = stage_->limits_v(axis);
  return {l.min_v, l.max_v};
}

core::Status Cell::manip_steps(int axis, long n) {
  if (n == 0) return {};
  if (axis != 2) tips_may_hide_ = false;  // the tips move in the image
  {
    auto lock = ctx_.devices().lock();
    auto r = manip_->move_steps(axis, n);
    if (!r)
      return fail(
          fmt::format("manipulator axis {}: {}; motion stopped", axis, r.error().message()));
  }
  fresh_.mark_moved();
  return {};
}

core::Status Cell::manip_px(const Vector2d& d_px) {
  const Matrix2d& J = cal.manip_px_per_step;
  if (std::abs(J.determinant()) < 1e-12) return fail("the manipulator is not calibrated");
  const Vector2d steps = J.inverse() * d_px;
  for (int a = 0; a < 2; ++a)
    if (auto st = manip_steps(a, std::lround(steps[a]))) return st;
  return {};
}

core::Status Cell::z_um(double dz_um_down) {
  return manip_steps(2, std::lround(dz_um_down / cal.z_um_per_step));
}

double Cell::max_opening() const { return gripper_ ? gripper_->max_opening_um() : 0; }

core::Status Cell::gripper_opening(double opening_um) {
  {
    auto lock = ctx_.devices().lock();
    auto r = gripper_->set_opening_um(opening_um);
    if (!r) return fail("gripper: " + r.error().message() + "; motion stopped");
    opening_um_ = *r;
  }
  fresh_.mark_moved();
  return {};
}

core::Result<double> Cell::force() {
  core::Result<double> f = Error(Errc::internal, "no gripper");
  {
    auto lock = ctx_.devices().lock();
    f = gripper_->force_un();
  }
  if (!f) return fail("gripper force sensor: " + f.error().message() + "; motion stopped");
  last_force_ = *f;
  force_log_.push_back({elapsed_sim_s(), static_cast<double>(phase_), *f});
  if (*f > p_.max_force_un) {
    const double was = opening_um_;
    (void)gripper_opening(std::min(max_opening(), opening_um_ + kBackOffUm));
    return fail(
        fmt::format("force {:.2f} uN over max_force_un {:.2f} uN: motion stopped, jaws "
                    "opened from {:.2f} to {:.2f} um",
                    *f, p_.max_force_un, was, opening_um_));
  }
  return *f;
}

void Cell::enter(Phase p) {
  phase_ = p;
  progress(fmt::format("{}: started", phase_name(p)), nullptr);
}

core::Error Cell::fail(const std::string& reason) const {
  return Error(Errc::failed_precondition, fmt::format("{}: {}", phase_name(phase_), reason));
}

core::Status Cell::fail_on(const core::Status& st) const {
  if (!st || st.code == make_error_code(Errc::cancelled)) return st;
  const std::string prefix = std::string(phase_name(phase_)) + ": ";
  if (st.message().rfind(prefix, 0) == 0) return st;
  return Error(st.code, prefix + st.message());
}

void Cell::progress(const std::string& text, const Scene* s, std::map<std::string, double> m) {
  Progress p;
  p.iteration = ++iteration_;
  p.message = text;
  p.fraction = (static_cast<int>(phase_) - 1) / 7.0;
  m["phase"] = static_cast<int>(phase_);
  m["force_un"] = last_force_;
  if (s && s->frame) p.frame_sequence = s->frame->header.sequence;
  if (s && s->part) {
    m["part_x_px"] = s->part->centre_px.x;
    m["part_y_px"] = s->part->centre_px.y;
    m["part_angle_deg"] = s->part->angle_deg;
  }
  if (s && s->tips) {
    m["tips_x_px"] = s->tips->centre_px.x;
    m["tips_y_px"] = s->tips->centre_px.y;
  }
  if (s && s->tips && s->part) {
    const Vector2d rel = s->rel_px() * s->pixel_um;
    m["rel_x_um"] = rel[0];
    m["rel_y_um"] = rel[1];
  }
  m["sim_s"] = elapsed_sim_s();
  p.metrics = std::move(m);
  ctx_.progress(p);
}

core::Status Cell::set_sem(const std::string& name, double value) {
  auto ch = ctx_.set_param(name, value);
  if (!ch) return fail(fmt::format("setting {} to {}: {}", name, value, ch.error().message()));
  fresh_.mark_param(*ch);
  return {};
}

core::Result<double> Cell::get_sem(const std::string& name) {
  auto v = ctx_.frames().get_param(name);
  if (!v) return fail(fmt::format("reading {}: {}", name, v.error().message()));
  return *v;
}

void Cell::end_phase() {
  const Scene* s = last_scene_.frame ? &last_scene_ : nullptr;
  const core::FramePtr f = s ? s->frame : last_frame_;
  if (!f) return;
  const auto dir = ctx_.run_dir().path() / "phases";
  std::error_code ec;
  std::filesystem::create_directories(dir, ec);
  cv::Mat img;
  cv::cvtColor(f->image, img, cv::COLOR_GRAY2BGR);
  if (img.depth() != CV_8U) img.convertTo(img, CV_8U, 1.0 / 256);
  if (s && s->tips) {
    cv::rectangle(img, s->tips->left_box, {0, 200, 255});
    cv::rectangle(img, s->tips->right_box, {0, 200, 255});
    cv::drawMarker(img, s->tips->centre_px, {0, 200, 255}, cv::MARKER_CROSS, 9);
  }
  if (s && s->part) cv::rectangle(img, s->part->box, {80, 255, 80});
  const auto name = fmt::format("{}_{}.png", static_cast<int>(phase_), phase_name(phase_));
  ctx_.note_write_error(io::write_png((dir / name).string(), img));
}

core::Status Cell::write_records(const nlohmann::json& placement) {
  const auto path = ctx_.run_dir().path() / "force.csv";
  std::ofstream out(path);
  out << "t_s,phase,force_un\n";
  for (const auto& r : force_log_)
    out << fmt::format("{:.4f},{},{:.4f}\n", r[0], phase_name(static_cast<Phase>(r[1])), r[2]);
  out.close();
  if (!out) {
    core::Status st = Error(Errc::unavailable, fmt::format("cannot write {}", path.string()));
    ctx_.note_write_error(st);
    return st;
  }
  if (placement.is_null()) return {};
  auto st = ctx_.run_dir().write_json("placement.json", placement);
  ctx_.note_write_error(st);
  return st;
}

}  // namespace semservo::tasks::handling
