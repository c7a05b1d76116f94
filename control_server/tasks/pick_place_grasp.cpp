// Phases d and e of pick-and-place: close with force control (small gap steps, a force reading
// each, stop at the grip force, never a command that would pass the maximum), verify the grasp
// (lifted, the part moves with the tips and not with the substrate, and the force holds), then
// carry: the stage moves the substrate under the held part, closed loop on the part's measured
// displacement on the substrate, the part watched between the tips all the way.
#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "pick_place.hpp"

namespace semservo::tasks::handling {

namespace {

constexpr double kFastStepUm = 3;     ///< closing step far from the part
constexpr double kFineStepUm = 0.1;   ///< closing step near the part
constexpr double kApproachGapUm = 2;  ///< fast closing stops this far outside the part
constexpr int kFineStepsPerFrame = 5;
constexpr double kContactUn = 0.3;
constexpr double kGraspLiftUm = 2;
constexpr double kProbeV = 4;          ///< stage test move of the grasp check
constexpr double kHoldFraction = 0.5;  ///< force under this share of the grip: the part is lost
constexpr double kCarryTolUm = 0.15;
constexpr int kCarryMaxIter = 60;
constexpr double kCarryGain = 0.7;
constexpr double kMaxStepV = 10;

/// The jaws closed to `opening` must show in the image, or they do not close.
core::Status check_jaws_follow(Cell& c, const Scene& s) {
  const double seen_um = s.tips->gap_px * s.pixel_um;
  if (seen_um > c.opening() + 3 && seen_um > c.plan.part_width_um + 3)
    return c.fail(
        fmt::format("the jaws do not close: commanded {:.1f} um, the image shows a "
                    "gap of {:.1f} um; motion stopped",
                    c.opening(), seen_um));
  return {};
}

core::Status close_fast(Cell& c) {
  const double stop_at = c.plan.part_width_um + kApproachGapUm;
  while (c.opening() > stop_at + 1e-6) {
    if (auto st = c.gripper_opening(std::max(stop_at, c.opening() - kFastStepUm))) return st;
    auto f = c.force();
    if (!f) return f.error();
    if (*f > kContactUn) break;  // touched early: the fine steps take over
  }
  auto s = c.look(true, c.plan.part0_px);
  if (!s) return s.error();
  return check_jaws_follow(c, *s);
}

/// Fine closing until the grip force; a step whose predicted force passes the maximum is not
/// commanded.
core::Status close_fine(Cell& c) {
  const auto& p = c.params();
  double f_prev = 0, f = 0;
  const double floor_um = c.plan.part_width_um - 2 * p.max_force_un / c.cal.stiffness_un_per_um;
  for (int k = 0;; ++k) {
    const double k_un = c.cal.stiffness_un_per_um;
    if (f + k_un * kFineStepUm > p.max_force_un) break;
    if (c.opening() - kFineStepUm < floor_um)
      return c.fail(
          fmt::format("no grip: {:.2f} uN with the jaws closed to {:.2f} um, under "
                      "the part's {:.2f} um: the jaws do not close on the part",
                      f, c.opening(), c.plan.part_width_um));
    if (auto st = c.gripper_opening(c.opening() - kFineStepUm)) return st;
    auto r = c.force();
    if (!r) return r.error();
    f_prev = f, f = *r;
    if (f > kContactUn && f - f_prev > 0.05)  // the slope past contact: the jaws' stiffness
      c.cal.stiffness_un_per_um = std::max(0.5 * k_un, (f - f_prev) / kFineStepUm);
    if (f >= p.grip_force_un) break;
    if ((k + 1) % kFineStepsPerFrame == 0) {
      auto fr = c.fresh_frame();
      if (!fr) return fr.error();
      c.progress(fmt::format("grasp: closing, {:.2f} um, {:.2f} uN", c.opening(), f), nullptr,
                 {{"opening_um", c.opening()}});
    }
  }
  if (f < kHoldFraction * p.grip_force_un)
    return c.fail(fmt::format("grip force {:.2f} uN short of {:.2f} uN", f, p.grip_force_un));
  c.plan.grasp_opening_um = c.opening();
  c.plan.grip_reading_un = f;
  return {};
}

/// Lifted a little, the part must stay between the tips while a small stage move shifts the
/// substrate, and the force must hold.
core::Status verify_grasp(Cell& c) {
  const long up = std::lround(kGraspLiftUm / c.cal.z_um_per_step);
  if (auto st = c.manip_steps(2, -up)) return st;
  c.plan.z_lift_steps += up;
  auto before = c.look(true, c.plan.part0_px);
  if (!before) return before.error();
  if (!before->part) return c.fail("part not seen between the tips after the lift");
  // Clear of where the gripper and the part are now and where they were in the start frame.
  std::vector<cv::Rect> then{c.plan.start_part_box};
  if (c.plan.start_tips)
    then.insert(then.end(), {c.plan.start_tips->left_box, c.plan.start_tips->right_box});
  c.plan.substrate_roi = substrate_roi(*before, 6, then);
  if (c.plan.substrate_roi.area() == 0) return c.fail("no substrate in view clear of the gripper");
  auto d0 = substrate_now(c, *before);
  if (!d0) return d0.error();
  if (auto st = c.stage_v(c.stage_voltage() + Vector2d(kProbeV, 0))) return st;
  auto after = c.look(true, {before->part->centre_px.x, before->part->centre_px.y});
  if (!after) return after.error();
  auto d1 = substrate_now(c, *after);
  if (!d1) return d1.error();
  const double sub_um = (*d1 - *d0).norm() * after->pixel_um;
  const double part_um =
      after->part ? (after->rel_px() - before->rel_px()).norm() * after->pixel_um : kNaN;
  auto f = c.force();
  if (!f) return f.error();
  c.progress(fmt::format("grasp: check, substrate moved {:.2f} um, part {:.2f} um, {:.2f} uN",
                         sub_um, part_um, *f),
             &*after, {{"probe_substrate_um", sub_um}, {"probe_part_um", part_um}});
  if (!(part_um < 0.5 * sub_um) || *f < kHoldFraction * c.params().grip_force_un)
    return c.fail(
        fmt::format("grasp not verified: the substrate moved {:.2f} um, the part "
                    "{:.2f} um against the tips, force {:.2f} uN",
                    sub_um, part_um, *f));
  c.plan.held_rel_px = after->rel_px();
  c.plan.held_angle_deg = after->part->angle_deg;
  c.plan.held_part_px = {after->part->centre_px.x, after->part->centre_px.y};
  return {};
}

}  // namespace

core::Status grasp(Cell& c) {
  if (auto st = close_fast(c)) return st;
  if (auto st = close_fine(c)) return st;
  return verify_grasp(c);
}

core::Status carry(Cell& c) {
  const auto& p = c.params();
  const long up = std::lround(std::max(0.0, p.lift_um - kGraspLiftUm) / c.cal.z_um_per_step);
  if (auto st = c.manip_steps(2, -up)) return st;
  c.plan.z_lift_steps += up;
  const Vector2d T = c.cal.stage_px_per_um * Vector2d(p.target_dx_um, p.target_dy_um);
  const Matrix2d Jinv = c.cal.stage_px_per_v.inverse();
  for (int it = 0; it < kCarryMaxIter; ++it) {
    auto s = c.look(true, c.plan.held_part_px);
    if (!s) return s.error();
    if (!s->part ||
        (s->rel_px() - c.plan.held_rel_px).norm() * s->pixel_um > 0.5 * c.plan.part_width_um)
      return c.fail("part lost: no longer between the finger tips; motion stopped");
    auto f = c.force();
    if (!f) return f.error();
    if (*f < kHoldFraction * p.grip_force_un)
      return c.fail(fmt::format("part lost: the grip force fell to {:.2f} uN; motion stopped", *f));
    auto D = substrate_now(c, *s);
    if (!D) return D.error();
    const Vector2d P = Vector2d(s->part->centre_px.x, s->part->centre_px.y) - c.plan.part0_px -
                       *D;  // the part's displacement on the substrate
    const Vector2d e_um = px_to_stage_um(c.cal, T - P);
    c.progress(fmt::format("carry: {:.2f} um to the target", e_um.norm()), &*s,
               {{"error_um", e_um.norm()}});
    if (e_um.norm() < kCarryTolUm) return {};
    Vector2d dv = kCarryGain * (Jinv * (P - T));
    if (dv.norm() > kMaxStepV) dv *= kMaxStepV / dv.norm();
    if (auto st = c.stage_v(c.stage_voltage() + dv)) return st;
  }
  return c.fail(fmt::format("did not reach the target within {:.2f} um in {} iterations",
                            kCarryTolUm, kCarryMaxIter));
}

}  // namespace semservo::tasks::handling
