// Phases f and g of pick-and-place: descend until the part meets the substrate (the force
// rises), open just past the part's width, tell a part stuck to a finger (the finger stays
// propped on the substrate: a force remains with the jaws open) and apply the release strategy
// (touch-off: press the finger on the substrate; wipe: a small lateral move while touching),
// re-check; then retract and verify the placement by image against the target.
#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "pick_place.hpp"

namespace semservo::tasks::handling {

namespace {

constexpr double kTouchStepUm = 0.05;
constexpr int kStepsPerFrame = 25;  ///< creep steps between two fresh frames
constexpr double kContactUn = 0.3;
constexpr double kReleaseGapUm = 0.2;  ///< opened this far past the part's width
constexpr double kStuckUn = 0.25;      ///< a force this high with the jaws open: stuck
constexpr double kWipeUm = 2;
constexpr double kMovedUm = 1.0;  ///< a part that moved this far on opening went with a finger
constexpr double kRetractUm = 5;
constexpr double kTolUm = 0.5, kTolDeg = 1.0;

/// Lowers the held part until the force rises (its bottom on the substrate).
core::Status descend_to_contact(Cell& c) {
  const double back_um = c.plan.z_lift_steps * c.cal.z_um_per_step;
  if (auto st = c.z_um(std::max(0.0, back_um - 0.5))) return st;
  auto f0 = c.force();
  if (!f0) return f0.error();
  // One step at a time: the press when the jaws open stays under what detaches a stuck part,
  // so a part left on a finger still props it (stuck_now).
  for (int k = 1; k * c.cal.z_um_per_step < 3.0; ++k) {
    if (auto st = c.manip_steps(2, 1)) return st;
    auto f = c.force();
    if (!f) return f.error();
    if (*f - *f0 > kContactUn) return {};
    if (k % kStepsPerFrame == 0)
      if (auto fr = c.fresh_frame(); !fr) return fr.error();
  }
  return c.fail("the part did not meet the substrate 2.5 um below its pick height");
}

/// Presses the fingers on the substrate until the force reaches `press_un` or falls back (the
/// stuck part let go and the fingers are free), then backs off to where they were.
core::Status touch_off(Cell& c, double press_un) {
  double down = 0, peak = 0;
  for (; down < 2.0; down += kTouchStepUm) {
    auto f = c.force();
    if (!f) return f.error();
    peak = std::max(peak, *f);
    if (*f >= press_un || (peak > 2 * kStuckUn && *f < 0.5 * peak)) break;
    if (auto st = c.z_um(kTouchStepUm)) return st;
  }
  return c.z_um(-down);
}

core::Status wipe(Cell& c, const Scene& s) {
  // Along the fingers, away from the tips: the stuck part drags on the substrate.
  Vector2d inward(s.tips->left_box.x + 0.5 * s.tips->left_box.width - s.tips->centre_px.x,
                  s.tips->left_box.y + 0.5 * s.tips->left_box.height - s.tips->centre_px.y);
  inward[0] = 0;
  if (inward.norm() < 1e-9) inward = {0, 1};
  const Vector2d d = inward.normalized() * (kWipeUm / s.pixel_um);
  if (auto st = touch_off(c, 0.3 * c.params().max_force_un)) return st;
  if (auto st = c.z_um(kTouchStepUm * 4)) return st;
  if (auto st = c.manip_px(d)) return st;
  return c.z_um(-kTouchStepUm * 4);
}

/// The force left with the jaws open: a stuck part props its finger on the substrate.
core::Result<bool> stuck_now(Cell& c) {
  auto f = c.force();
  if (!f) return f.error();
  return *f > kStuckUn;
}

core::Status apply_strategy(Cell& c, const Scene& s) {
  const std::string& how = c.params().release_strategy;
  if (how == "touch-off" || how == "both") {
    if (auto st = touch_off(c, 0.4 * c.params().max_force_un)) return st;
    auto stuck = stuck_now(c);
    if (!stuck) return stuck.error();
    c.progress(fmt::format("release: touch-off, {}", *stuck ? "still stuck" : "detached"), &s);
    if (!*stuck) return {};
  }
  if (how == "wipe" || how == "both") {
    if (auto st = wipe(c, s)) return st;
    auto stuck = stuck_now(c);
    if (!stuck) return stuck.error();
    c.progress(fmt::format("release: wipe, {}", *stuck ? "still stuck" : "detached"), &s);
    if (!*stuck) return {};
  }
  return c.fail(
      fmt::format("the part stays stuck to a finger after the release strategy "
                  "'{}'",
                  how));
}

/// Opened fully, the part must stay where it was let go (a stuck one goes with its finger).
core::Status open_and_recheck(Cell& c, const Vector2d& let_go_px) {
  if (auto st = c.z_um(-kRetractUm * 0.2)) return st;
  if (auto st = c.gripper_opening(c.max_opening())) return st;
  auto s = c.look(true, let_go_px);
  if (!s) return s.error();
  if (!s->part) return c.fail("the part is not in view after opening the jaws");
  const double moved_um =
      (Vector2d(s->part->centre_px.x, s->part->centre_px.y) - let_go_px).norm() * s->pixel_um;
  c.progress(fmt::format("release: jaws open, the part moved {:.2f} um", moved_um), &*s,
             {{"release_moved_um", moved_um}});
  if (moved_um < kMovedUm) return {};
  c.plan.sticking = true;
  return c.fail(
      fmt::format("the part went {:.2f} um with a finger when the jaws opened: it "
                  "stays stuck",
                  moved_um));
}

}  // namespace

core::Status release(Cell& c) {
  if (auto st = descend_to_contact(c)) return st;
  auto held = c.look(true, c.plan.held_part_px);
  if (!held) return held.error();
  if (!held->part) return c.fail("the part is not between the tips before the release");
  const Vector2d let_go(held->part->centre_px.x, held->part->centre_px.y);
  if (auto st = c.gripper_opening(c.plan.part_width_um + kReleaseGapUm)) return st;
  auto stuck = stuck_now(c);
  if (!stuck) return stuck.error();
  if (*stuck) {
    c.plan.sticking = true;
    c.progress("release: sticking: a force remains with the jaws open", &*held, {{"sticking", 1}});
    if (auto st = apply_strategy(c, *held)) return st;
  }
  if (auto st = open_and_recheck(c, let_go)) return st;
  c.plan.released = true;
  return {};
}

core::Status verify(Cell& c) {
  const auto& p = c.params();
  if (auto st = c.z_um(-kRetractUm)) return st;
  auto s = c.look(true, c.plan.held_part_px);
  if (!s) return s.error();
  if (!s->part) return c.fail("the part is not in view after the retract");
  std::string why;
  auto d = substrate_shift(c.plan.substrate_ref, as_float(*s->frame), c.plan.substrate_roi, &why);
  if (!d) return c.fail("substrate displacement not measured: " + why);
  const Vector2d D = c.plan.substrate_ref_offset_px + *d;
  const Vector2d P = Vector2d(s->part->centre_px.x, s->part->centre_px.y) - c.plan.part0_px - D;
  const Vector2d d_um = px_to_stage_um(c.cal, P);
  const Vector2d target(p.target_dx_um, p.target_dy_um);
  const double err = (d_um - target).norm();
  const double angle = stage_angle_deg(c.cal, s->part->angle_deg);
  const double want = std::isfinite(p.target_rotation_deg)
                          ? p.target_rotation_deg
                          : stage_angle_deg(c.cal, c.plan.held_angle_deg);
  const double angle_err = std::abs(fold_square_deg(angle - want));
  const nlohmann::json placement = {{"dx_um", d_um[0]},
                                    {"dy_um", d_um[1]},
                                    {"angle_deg", angle},
                                    {"error_um", err},
                                    {"angle_error_deg", angle_err},
                                    {"target_dx_um", target[0]},
                                    {"target_dy_um", target[1]},
                                    {"target_angle_deg", want},
                                    {"sticking", c.plan.sticking}};
  if (auto st = c.write_records(placement)) return st;
  c.ctx().result_metric("error_um", err);
  c.ctx().result_metric("angle_error_deg", angle_err);
  c.progress(fmt::format("verify: placed {:.2f} um, {:.2f} deg from the target", err, angle_err),
             &*s, {{"error_um", err}, {"angle_error_deg", angle_err}});
  if (err > kTolUm || angle_err > kTolDeg)
    return c.fail(
        fmt::format("placement {:.2f} um and {:.2f} deg from the target (tolerance "
                    "{} um, {} deg)",
                    err, angle_err, kTolUm, kTolDeg));
  return {};
}

}  // namespace semservo::tasks::handling
