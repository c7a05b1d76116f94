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
constexpr double kCheckGapUm = 16;  ///< the image checks the jaws down to this gap
constexpr double kContactUn = 0.3;
constexpr double kGraspLiftUm = 2;
constexpr double kProbeV = 4;       ///< stage test move of the grasp check
constexpr double kProbeMinUm = 2;   ///< the probe moves the substrate about this far
constexpr double kHeldShare = 0.5;  ///< of the free part's contrast at the grip point
constexpr int kCentreFrames = 8;
constexpr double kHeldSearchUm = 1.5;  ///< the held part seen this near the estimate
constexpr double kHoldFraction = 0.5;  ///< force under this share of the grip: the part is lost
constexpr double kCarryTolUm = 0.15;
constexpr int kCarryMaxIter = 60;
constexpr double kCarryGain = 0.7;
/// Within this of the target the stage's hysteresis dominates its small moves (a reversed
/// move first barely moves it, then catches up): a lower gain keeps the loop from hunting.
constexpr double kFineUm = 1.0;
constexpr double kFineGain = 0.35;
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

/// The grip point's contrast against the substrate region, as a share of the free part's
/// (measured between the open jaws at the end of the alignment): about 1 with the part held
/// there, about 0 once it is gone.
double held_share(const Cell& c, const Scene& s) {
  const double k =
      grip_contrast(c.plan.held_part_px, c.params().part_size_um, s, c.plan.substrate_roi);
  return k / c.plan.part_contrast;
}

core::Status close_fast(Cell& c) {
  const double stop_at = c.plan.part_width_um + kApproachGapUm;
  // The image check comes while the gap is still wide enough for the locator to see both tips.
  bool checked = false;
  while (c.opening() > stop_at + 1e-6) {
    if (auto st = c.gripper_opening(std::max(stop_at, c.opening() - kFastStepUm))) return st;
    auto f = c.force();
    if (!f) return f.error();
    if (*f > kContactUn) break;  // touched early: the fine steps take over
    if (!checked) {              // each step until the locator has seen the tips at the new gap
      auto s = c.look(true);
      if (!s) return s.error();
      if (!s->tips_seen) continue;
      if (auto st = check_jaws_follow(c, *s)) return st;
      checked = c.opening() < c.plan.part_width_um + kCheckGapUm;
    }
  }
  return {};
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

/// Closes the jaws on the part (fast, then under force control) and returns the substrate's
/// displacement once they hold it.
core::Result<Vector2d> close_on_part(Cell& c) {
  c.tips_may_hide(true);
  if (auto st = close_fast(c)) return st;
  if (auto st = close_fine(c)) return st;
  auto held = c.look(false);
  if (!held) return held.error();
  return substrate_now(c, *held);
}

/// Lifted a little, the part must stay at the grip point while a small stage move shifts the
/// substrate (it moved with the tips, not with the substrate), and the force must hold.
core::Status verify_grasp(Cell& c) {
  const long up = std::lround(kGraspLiftUm / c.cal.z_um_per_step);
  if (auto st = c.manip_steps(2, -up)) return st;
  c.plan.z_lift_steps += up;
  // Squeezed, the part sits on the jaws' centre line, at the height along the fingers it had
  // when the jaws took it (grasp() measured it).
  c.plan.held_part_px = {c.plan.aligned_tips_x_px, c.plan.squeezed_part_y_px};
  auto before = c.look(false);
  if (!before) return before.error();
  // Where the locator sees the held part between the closed jaws (their mask excluded), if it
  // does near the estimate: the jaws' centre line from the open tips may be off by a pixel.
  const vision::FingerTips* t = before->tips_seen ? &*before->tips : nullptr;
  if (t) {
    const auto parts =
        vision::find_parts(before->frame->image, c.params().part_size_um / before->pixel_um,
                           c.gripper_mask(*before, 1));
    for (const auto& q : parts) {
      const Vector2d at(q.centre_px.x, q.centre_px.y);
      if ((at - c.plan.held_part_px).norm() * before->pixel_um < kHeldSearchUm) {
        c.progress(fmt::format("grasp: the held part seen {:.2f} um from the jaws' centre line",
                               (at - c.plan.held_part_px).norm() * before->pixel_um),
                   &*before);
        c.plan.held_part_px = at;
        break;
      }
    }
  }
  auto d0 = substrate_now(c, *before);
  if (!d0) return d0.error();
  const double k0 = held_share(c, *before);
  if (auto st = c.stage_v(c.stage_voltage() + Vector2d(kProbeV, 0))) return st;
  auto after = c.look(false);
  if (!after) return after.error();
  auto d1 = substrate_now(c, *after);
  if (!d1) return d1.error();
  const double sub_um = (*d1 - *d0).norm() * after->pixel_um;
  const double k1 = held_share(c, *after);
  auto f = c.force();
  if (!f) return f.error();
  c.progress(fmt::format("grasp: check, substrate moved {:.2f} um, part contrast {:.2f} and "
                         "{:.2f} of the free part's, {:.2f} uN",
                         sub_um, k0, k1, *f),
             &*after, {{"probe_substrate_um", sub_um}, {"held_contrast", k1}});
  if (!(sub_um > 0.5 * kProbeMinUm) || k0 < kHeldShare || k1 < kHeldShare ||
      *f < kHoldFraction * c.params().grip_force_un)
    return c.fail(
        fmt::format("grasp not verified: the substrate moved {:.2f} um, the grip point kept "
                    "{:.2f} then {:.2f} of the part's contrast, force {:.2f} uN",
                    sub_um, k0, k1, *f));
  c.plan.held_angle_deg = c.plan.jaw_angle_deg;
  return {};
}

}  // namespace

core::Status grasp(Cell& c) {
  // The stage creeps on (logarithmically) after the alignment's moves: align again, jaws open
  // and the tips at grip height, right before they close.
  if (auto st = align(c)) return st;
  // The jaws' centre line, where the squeeze puts the part, averaged over a few frames; and the
  // free part along the fingers, on the substrate (which creeps on with the stage until the
  // jaws take the part).
  double sum = 0, along = 0;
  int seen = 0;
  for (int k = 0; k < kCentreFrames; ++k) {
    auto s = c.look(true, c.plan.aligned_part_px);
    if (!s) return s.error();
    sum += s->tips->centre_px.x;
    auto D = substrate_now(c, *s);
    if (!D) return D.error();
    if (s->part) along += s->part->centre_px.y - (*D)[1], ++seen;
  }
  if (seen == 0) return c.fail("the part was lost between the open jaws");
  c.plan.aligned_tips_x_px = sum / kCentreFrames;
  auto D = close_on_part(c);
  if (!D) return D.error();
  // Held now: where the substrate had taken the part when the jaws closed on it.
  c.plan.squeezed_part_y_px = along / seen + (*D)[1];
  return verify_grasp(c);
}

core::Status grasp_again(Cell& c, double centre_x_px, double along_y_px, double lower_um) {
  if (auto st = c.z_um(lower_um)) return st;
  auto D = close_on_part(c);
  if (!D) return D.error();
  c.plan.held_part_px = {centre_x_px, along_y_px + (*D)[1]};
  const long up = std::lround(kGraspLiftUm / c.cal.z_um_per_step);
  if (auto st = c.manip_steps(2, -up)) return st;
  c.plan.z_lift_steps = up;
  auto s = c.look(false);
  if (!s) return s.error();
  auto f = c.force();
  if (!f) return f.error();
  const double share = held_share(c, *s);
  if (share < kHeldShare || *f < kHoldFraction * c.params().grip_force_un)
    return c.fail(
        fmt::format("the part was not taken again: the grip point shows {:.2f} of its contrast, "
                    "force {:.2f} uN",
                    share, *f));
  return {};
}

core::Status servo_held(Cell& c, double tol_um, int max_iter) {
  const auto& p = c.params();
  const Vector2d T = c.cal.stage_px_per_um * Vector2d(p.target_dx_um, p.target_dy_um);
  const Matrix2d Jinv = c.cal.stage_px_per_v.inverse();
  for (int it = 0; it < max_iter; ++it) {
    auto s = c.look(false);
    if (!s) return s.error();
    const double share = held_share(c, *s);
    if (share < kHeldShare)
      return c.fail(
          fmt::format("part lost: the grip point shows {:.2f} of the part's contrast; "
                      "motion stopped",
                      share));
    auto f = c.force();
    if (!f) return f.error();
    if (*f < kHoldFraction * p.grip_force_un)
      return c.fail(fmt::format("part lost: the grip force fell to {:.2f} uN; motion stopped", *f));
    auto D = substrate_now(c, *s);
    if (!D) return D.error();
    const Vector2d P = c.plan.held_part_px - c.plan.part0_px - *D;  // on the substrate
    const Vector2d e_um = px_to_stage_um(c.cal, T - P);
    c.progress(fmt::format("{}: {:.2f} um to the target", phase_name(c.phase()), e_um.norm()), &*s,
               {{"error_um", e_um.norm()}});
    if (e_um.norm() < tol_um) return {};
    Vector2d dv = (e_um.norm() < kFineUm ? kFineGain : kCarryGain) * (Jinv * (P - T));
    if (dv.norm() > kMaxStepV) dv *= kMaxStepV / dv.norm();
    if (auto st = c.stage_v(c.stage_voltage() + dv)) return st;
  }
  return c.fail(
      fmt::format("did not reach the target within {:.2f} um in {} iterations", tol_um, max_iter));
}

core::Status carry(Cell& c) {
  const auto& p = c.params();
  const long up = std::lround(std::max(0.0, p.lift_um - kGraspLiftUm) / c.cal.z_um_per_step);
  if (auto st = c.manip_steps(2, -up)) return st;
  c.plan.z_lift_steps += up;
  return servo_held(c, kCarryTolUm, kCarryMaxIter);
}

}  // namespace semservo::tasks::handling
