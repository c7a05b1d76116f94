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
/// The verification's own uncertainty (averages over kVerifyFrames of a 7 px part and of the
/// substrate's registration, which scatters 0.1-0.3 px frame to frame; 8-frame averages were
/// 0.1-0.3 um off the simulator's truth, and under strong drift one success was 0.53 um off by
/// truth, so the average is now over 16), taken off the tolerance so that a placement just
/// outside it is not reported as a success.
constexpr double kVerifyMarginUm = 0.1;
constexpr double kFinalTolUm = 0.15;
constexpr int kVerifyFrames = 16;
constexpr double kZoom = 3, kMaxShiftUm = 50;
constexpr int kFinalIter = 10;
/// A part found further than this from the target after the release is taken again and
/// corrected, at most kMaxReplaces times.
constexpr double kReplaceTolUm = 0.2;
constexpr int kMaxReplaces = 2;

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
    // One step back: the part stays on the substrate, pressed lightly.
    if (*f - *f0 > kContactUn) return c.manip_steps(2, -1);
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
  c.tips_may_hide(false);  // open: the locator sees the tips and the part apart again
  auto s = c.look(true, let_go_px);
  if (!s) return s.error();
  if (!s->part) return c.fail("the part is not in view after opening the jaws");
  const double moved_um =
      (Vector2d(s->part->centre_px.x, s->part->centre_px.y) - let_go_px).norm() * s->pixel_um;
  c.progress(fmt::format("release: jaws open, the part moved {:.2f} um", moved_um), &*s,
             {{"release_moved_um", moved_um}});
  if (moved_um < kMovedUm) return {};
  // It went with a finger: stuck (the force did not show it). The strategy frees it where it
  // is now, off the target; the verification then says by how much.
  c.plan.sticking = true;
  c.progress(fmt::format("release: sticking: the part went {:.2f} um with a finger", moved_um), &*s,
             {{"sticking", 1}});
  if (auto st = apply_strategy(c, *s)) return st;
  const Vector2d stuck_at(s->part->centre_px.x, s->part->centre_px.y);
  if (auto st = c.manip_px(-kWipeUm / s->pixel_um * inward(*s->tips))) return st;
  auto t = c.look(true, stuck_at);
  if (!t) return t.error();
  if (!t->part) return c.fail("the part is not in view after the release strategy");
  const double again_um =
      (Vector2d(t->part->centre_px.x, t->part->centre_px.y) - stuck_at).norm() * t->pixel_um;
  if (again_um > kMovedUm)
    return c.fail(
        fmt::format("the part still follows a finger ({:.2f} um) after the release "
                    "strategy",
                    again_um));
  return {};
}

/// The part's displacement on the substrate since the start (px), averaged over kVerifyFrames.
core::Result<Vector2d> measure_placement(Cell& c) {
  Vector2d sum(0, 0), near = c.plan.held_part_px;
  for (int k = 0; k < kVerifyFrames; ++k) {
    auto s = c.look(true, near);
    if (!s) return s.error();
    if (!s->part) return c.fail("the part is not in view after the retract");
    auto D = substrate_now(c, *s);
    if (!D) return D.error();
    near = {s->part->centre_px.x, s->part->centre_px.y};
    sum += near - c.plan.part0_px - *D;
  }
  return Vector2d(sum / kVerifyFrames);
}

/// Puts the held part down at the target: down to the substrate, a last correction of the stage
/// (it creeps), the jaws opened, a part stuck to a finger freed.
core::Status put_down(Cell& c) {
  if (auto st = descend_to_contact(c)) return st;
  // The stage crept since the carry converged: the last correction, the part on the substrate.
  // Best effort: what is left shows in the verification.
  if (auto st = servo_held(c, kFinalTolUm, kFinalIter);
      st && st.message().find("did not reach") == std::string::npos)
    return st;
  auto held = c.look(false);
  if (!held) return held.error();
  const Vector2d let_go = c.plan.held_part_px;
  if (auto st = c.gripper_opening(c.plan.part_width_um + kReleaseGapUm)) return st;
  auto stuck = stuck_now(c);
  if (!stuck) return stuck.error();
  if (*stuck) {
    c.plan.sticking = true;
    c.progress("release: sticking: a force remains with the jaws open", &*held, {{"sticking", 1}});
    if (auto st = apply_strategy(c, *held)) return st;
  }
  return open_and_recheck(c, let_go);
}

}  // namespace

core::Status release(Cell& c) {
  const auto& p = c.params();
  const Vector2d target(p.target_dx_um, p.target_dy_um);
  for (int attempt = 1;; ++attempt) {
    if (auto st = put_down(c)) return st;
    // Where the held part really was comes out only now: between closed jaws the locator
    // cannot tell the part from the fingers, so the carry placed an estimate of it. The free
    // part, measured as the verification will, says how far off it lies.
    const Vector2d let_go_substrate = c.plan.substrate_last_px;
    auto P = measure_placement(c);
    if (!P) return P.error();
    const double err = (px_to_stage_um(c.cal, *P) - target).norm();
    if (err <= kReplaceTolUm || attempt > kMaxReplaces) break;
    c.progress(fmt::format("release: the part lies {:.2f} um from the target; taking it again "
                           "to correct it ({} of {})",
                           err, attempt, kMaxReplaces),
               nullptr, {{"error_um", err}, {"replace", attempt}});
    // The jaws let it go on their centre line; on the substrate it lies at part0 + P.
    const Vector2d on_substrate = c.plan.part0_px + *P;
    if (auto st = grasp_again(c, on_substrate[0] + let_go_substrate[0], on_substrate[1],
                              kRetractUm * 0.2))
      return st;
  }
  c.plan.released = true;
  return {};
}

/// The part's angle (image axes) in frames zoomed on it (x3): a 7 px part's outline gives its
/// angle to a few degrees, a 21 px one's to a fraction of one.
core::Result<double> zoomed_angle(Cell& c, const Vector2d& part_px, double pixel_um) {
  double mag = 0, sx = 0, sy = 0;
  for (auto [name, v] :
       {std::pair{"magnification", &mag}, {"beam_shift_x_um", &sx}, {"beam_shift_y_um", &sy}}) {
    auto r = c.get_sem(name);
    if (!r) return r.error();
    *v = *r;
  }
  const auto& h = c.ctx().frames().latest()->header;
  const Vector2d centre(0.5 * h.width, 0.5 * h.height);
  const Vector2d shift = Vector2d(sx, sy) + (part_px - centre) * pixel_um;
  const double zx = std::clamp(shift[0], -kMaxShiftUm, kMaxShiftUm);
  const double zy = std::clamp(shift[1], -kMaxShiftUm, kMaxShiftUm);
  const Vector2d expect =
      centre + kZoom * (part_px - centre - (Vector2d(zx, zy) - Vector2d(sx, sy)) / pixel_um);
  core::Status st;
  double sum = 0;
  int n = 0;
  for (auto [name, v] :
       {std::pair{"beam_shift_x_um", zx}, {"beam_shift_y_um", zy}, {"magnification", mag * kZoom}})
    if (!st) st = c.set_sem(name, v);
  for (int k = 0; k < kVerifyFrames && !st; ++k) {
    auto f = c.fresh_frame();
    if (!f) {
      st = f.error();
      break;
    }
    const double px_um = (*f)->header.pixel_size_nm * 1e-3;
    double best = 1e300;
    std::optional<double> a;
    for (const auto& q : vision::find_parts((*f)->image, c.params().part_size_um / px_um)) {
      const double d = std::hypot(q.centre_px.x - expect[0], q.centre_px.y - expect[1]);
      if (d < best) best = d, a = q.angle_deg;
    }
    if (a && best < kZoom * c.params().part_size_um / pixel_um) sum += *a, ++n;
  }
  for (auto [name, v] :
       {std::pair{"magnification", mag}, {"beam_shift_x_um", sx}, {"beam_shift_y_um", sy}})
    if (auto r = c.set_sem(name, v); r && !st) st = r;
  if (st) return st;
  if (n == 0) return c.fail("the part was not found in the zoomed frames");
  return sum / n;
}

core::Status verify(Cell& c) {
  const auto& p = c.params();
  if (auto st = c.z_um(-kRetractUm)) return st;
  auto P = measure_placement(c);
  if (!P) return P.error();
  auto s = c.look(true, c.plan.held_part_px);
  if (!s) return s.error();
  if (!s->part) return c.fail("the part is not in view after the retract");
  auto image_angle = zoomed_angle(c, {s->part->centre_px.x, s->part->centre_px.y}, s->pixel_um);
  if (!image_angle) return image_angle.error();
  const Vector2d d_um = px_to_stage_um(c.cal, *P);
  const Vector2d target(p.target_dx_um, p.target_dy_um);
  const double err = (d_um - target).norm();
  const double angle = stage_angle_deg(c.cal, *image_angle);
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
             &*s,
             {{"error_um", err},
              {"angle_error_deg", angle_err},
              {"image_angle_deg", *image_angle},
              {"jaw_angle_deg", c.plan.held_angle_deg}});
  if (err > kTolUm - kVerifyMarginUm || angle_err > kTolDeg)
    return c.fail(
        fmt::format("placement {:.2f} um and {:.2f} deg from the target (tolerance {} um less "
                    "{} um for the measurement's own uncertainty, {} deg)",
                    err, angle_err, kTolUm, kVerifyMarginUm, kTolDeg));
  return {};
}

}  // namespace semservo::tasks::handling
