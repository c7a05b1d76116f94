// Phases b and c of pick-and-place: align the open gripper over the part by image-based
// servoing of the part-minus-tips position (the manipulator moves the tips), then approach in z
// by inter-object depth from focus (thesis 4.2, eq. 4.24), refocusing at every checkpoint and
// never descending past the measured depth minus the margin without a fresh measurement; the
// last micrometres creep with the force sensor until the fingers touch the substrate.
#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "pick_place.hpp"
#include "semservo/vision/depth_from_focus.hpp"
#include "semservo/vision/sharpness.hpp"

namespace semservo::tasks::handling {

namespace {

constexpr double kAlignTolUm = 0.3;
constexpr int kAlignMaxIter = 60;
constexpr double kAlignStepPx = 8;  ///< largest stage step per frame (the substrate followed)
constexpr double kAlignGain = 0.8;
constexpr int kTeachMarginPx = 2;
constexpr int kStartFrames = 8;
constexpr int kFocusSamples = 13;
constexpr double kZoom = 3;             ///< magnification factor of the depth measurement
constexpr double kDffApertureUm = 100;  ///< the largest aperture: the smallest depth of focus
constexpr double kMaxShiftUm = 50;      ///< the beam shift's range
constexpr double kMinPeakRise = 0.02;   ///< a sharpness curve must rise this much (relative)
constexpr double kBlindCreepUm = 100;
constexpr double kFirstGuessUm = 100;  ///< sweep wide enough for a gripper this high
constexpr double
    kFirstDescent = 0.3,
    kDescent = 0.7;  ///< of the room left   ///< creep budget when depth from focus found no peak
constexpr int kMaxCheckpoints = 8;
constexpr double kCreepZoneUm = 4;    ///< below this much room the approach creeps
constexpr double kCreepStepUm = 0.1;  ///< one force reading per step
constexpr double kChunkUm = 0.5;
constexpr double kMinStretchUm = 6;  ///< shortest creep between two depth measurements      ///<
                                     ///< fast descent: one force reading per chunk
constexpr int kCreepStepsPerFrame = 5;
constexpr double kContactUn = 0.3;     ///< force rise that means contact
constexpr double kGripHeightUm = 1.0;  ///< tips above the substrate when closing

/// One sharpness curve over the focus sweep and its peak (fine WD, mm).
struct Curve {
  std::vector<double> wd, s;
  double peak_wd() const;
};

double Curve::peak_wd() const {
  const auto it = std::max_element(s.begin(), s.end());
  const auto i = static_cast<std::size_t>(it - s.begin());
  if (i == 0 || i + 1 >= s.size()) return wd[i];
  // Parabola through the peak sample and its neighbours (equal spacing).
  const double a = s[i - 1], b = s[i], c = s[i + 1];
  const double den = a - 2 * b + c;
  const double off = den < 0 ? 0.5 * (a - c) / den : 0;
  return wd[i] + std::clamp(off, -1.0, 1.0) * (wd[i + 1] - wd[i]);
}

struct Depth {
  double dz_um = 0;           ///< tips above the part's top face
  double uncertainty_um = 0;  ///< of that
  double wd_part_mm = 0;
  bool valid = false;  ///< both curves peaked inside the sweep
};

cv::Rect part_roi(const Scene& s) {
  const cv::Rect b = s.part->box;
  const int g = std::max(3, b.width / 2);
  return cv::Rect(b.x - g, b.y - g, b.width + 2 * g, b.height + 2 * g);
}

/// The SEM settings depth from focus changes, put back when it ends.
struct Optics {
  double magnification = 0, aperture_um = 0, shift_x_um = 0, shift_y_um = 0;
  static core::Result<Optics> read(Cell& c) {
    Optics o;
    for (auto [name, v] : {std::pair{"magnification", &o.magnification},
                           {"aperture_um", &o.aperture_um},
                           {"beam_shift_x_um", &o.shift_x_um},
                           {"beam_shift_y_um", &o.shift_y_um}}) {
      auto r = c.get_sem(name);
      if (!r) return r.error();
      *v = *r;
    }
    return o;
  }
  core::Status apply(Cell& c) const {
    for (auto [name, v] : {std::pair{"beam_shift_x_um", shift_x_um},
                           {"beam_shift_y_um", shift_y_um},
                           {"magnification", magnification},
                           {"aperture_um", aperture_um}})
      if (auto st = c.set_sem(name, v)) return st;
    return {};
  }
};

/// A curve peaks when it rises clearly above its ends and its maximum is not at an end.
bool peaked(const Curve& k) {
  const auto [lo, hi] = std::minmax_element(k.s.begin(), k.s.end());
  const auto i = hi - k.s.begin();
  return i > 0 && i + 1 < static_cast<long>(k.s.size()) && (*hi - *lo) > kMinPeakRise * *hi;
}

/// One sweep of the fine WD around `centre_mm`, scoring the part's and the fingers' regions.
core::Status sweep(Cell& c, double centre_mm, double span_um, const cv::Rect& roi_part,
                   const std::array<cv::Rect, 2>& roi_tips, Curve& part, Curve& tips) {
  const auto fn = vision::SharpnessFunction::normalized_variance;
  for (int k = 0; k < kFocusSamples; ++k) {
    const double wd = centre_mm + span_um * 1e-3 * (k / (kFocusSamples - 1.0) - 0.5);
    if (auto st = c.set_wd_mm(wd)) return st;
    auto f = c.fresh_frame();
    if (!f) return f.error();
    const cv::Rect all({0, 0}, (*f)->image.size());
    part.wd.push_back(wd), tips.wd.push_back(wd);
    part.s.push_back(vision::sharpness((*f)->image, fn, roi_part & all));
    tips.s.push_back(vision::sharpness((*f)->image, fn, roi_tips[0] & all) +
                     vision::sharpness((*f)->image, fn, roi_tips[1] & all));
  }
  return {};
}

/// Depth from focus (thesis 4.2, eq. 4.24): zoomed on the tips (beam shift, magnification x3,
/// the largest aperture: the depth of focus shrinks to tens of um), a sweep of the fine WD
/// across both objects, the sharpness peaks of the part's region and of the fingers; the
/// optics are put back and the focus set on the part (the checkpoint's refocus).
core::Result<Depth> measure_depth(Cell& c, const Scene& s, double dz_guess_um) {
  auto saved = Optics::read(c);
  if (!saved) return saved.error();
  const auto& h = s.frame->header;
  const Vector2d centre(0.5 * h.width, 0.5 * h.height);
  const Vector2d tips(s.tips->centre_px.x, s.tips->centre_px.y);
  Optics zoom = *saved;
  zoom.magnification = saved->magnification * kZoom;
  zoom.aperture_um = kDffApertureUm;
  const Vector2d want =
      Vector2d(saved->shift_x_um, saved->shift_y_um) + (tips - centre) * s.pixel_um;
  zoom.shift_x_um = std::clamp(want[0], -kMaxShiftUm, kMaxShiftUm);
  zoom.shift_y_um = std::clamp(want[1], -kMaxShiftUm, kMaxShiftUm);
  const Vector2d moved_px = (Vector2d(zoom.shift_x_um, zoom.shift_y_um) -
                             Vector2d(saved->shift_x_um, saved->shift_y_um)) /
                            s.pixel_um;
  const auto map = [&](const cv::Rect& r) {
    const Vector2d tl = centre + kZoom * (Vector2d(r.x, r.y) - centre - moved_px);
    return cv::Rect(static_cast<int>(tl[0]), static_cast<int>(tl[1]),
                    static_cast<int>(r.width * kZoom), static_cast<int>(r.height * kZoom));
  };
  if (auto st = zoom.apply(c)) return st;
  const double dof_um = vision::depth_of_focus_um(s.pixel_um / kZoom, kDffApertureUm, h.wd_mm);
  const double span_um = std::max(dz_guess_um, 5.0) + std::max(dof_um, 20.0);
  Curve part, tips_curve;
  const core::Status swept =
      sweep(c, h.wd_mm - 0.5 * dz_guess_um * 1e-3, span_um, map(part_roi(s)),
            {map(s.tips->left_box), map(s.tips->right_box)}, part, tips_curve);
  if (auto st = saved->apply(c)) return st;
  if (swept) return swept;
  Depth d;
  d.valid = peaked(part) && peaked(tips_curve);
  d.wd_part_mm = d.valid ? part.peak_wd() : h.wd_mm;
  d.dz_um = (d.wd_part_mm - tips_curve.peak_wd()) * 1e3;
  d.uncertainty_um = 0.5 * span_um / (kFocusSamples - 1);
  if (auto st = c.set_wd_mm(d.wd_part_mm)) return st;
  return d;
}

/// Descends in creep steps reading the force until it rises by kContactUn over its value at the
/// start (contact), at most `budget_um`. Returns the distance crept (NaN: no contact).
core::Result<double> creep_to_contact(Cell& c, double budget_um, const char* what) {
  auto f0 = c.force();
  if (!f0) return f0.error();
  double crept = 0;
  for (int k = 0; crept < budget_um; ++k) {
    if (auto st = c.z_um(kCreepStepUm)) return st;
    crept += kCreepStepUm;
    auto f = c.force();
    if (!f) return f.error();
    if (*f - *f0 > kContactUn) return crept;
    if ((k + 1) % kCreepStepsPerFrame == 0) {
      auto fr = c.fresh_frame();
      if (!fr) return fr.error();
      c.progress(fmt::format("{}: creeping, {:.1f} um", phase_name(c.phase()), crept), nullptr,
                 {{"crept_um", crept}});
    }
  }
  (void)what;
  return kNaN;
}

}  // namespace

/// The part's position on the substrate, in the reference frame's pixels, averaged over
/// kStartFrames frames (the substrate followed: the stage creeps).
core::Result<Vector2d> average_part(Cell& c, const Vector2d& first) {
  Vector2d sum = first, near = first;
  for (int k = 1; k < kStartFrames; ++k) {
    auto t = c.look(true, near);
    if (!t) return t.error();
    if (!t->part) return c.fail("the part was lost at the start");
    auto D = substrate_now(c, *t);
    if (!D) return D.error();
    near = {t->part->centre_px.x, t->part->centre_px.y};
    sum += near - *D;
  }
  return Vector2d(sum / kStartFrames);
}

/// The part moves along y by the stage (towards the tips: the gripper stays in its band of the
/// field, clear of the substrate region), the tips along x by the manipulator; each frame the
/// substrate's displacement is followed.
core::Status align(Cell& c) {
  Vector2d near =
      std::isfinite(c.plan.aligned_part_px[0]) ? c.plan.aligned_part_px : c.plan.part0_px;
  const Matrix2d Jinv = c.cal.stage_px_per_v.inverse();
  for (int it = 0; it < kAlignMaxIter; ++it) {
    auto s = c.look(true, near);
    if (!s) return s.error();
    if (!s->part) return c.fail("part lost while aligning");
    if (auto d = substrate_now(c, *s); !d) return d.error();
    near = {s->part->centre_px.x, s->part->centre_px.y};
    // The part's centre half a side inside the gap, so the jaws close on all of it.
    const Vector2d e =
        s->rel_px() - inward(*s->tips) * (0.5 * c.params().part_size_um / s->pixel_um);
    const double e_um = e.norm() * s->pixel_um;
    c.progress(fmt::format("align: part-minus-tips {:.2f} um", e_um), &*s, {{"error_um", e_um}});
    if (e_um < kAlignTolUm) {
      c.plan.held_templ = vision::teach_part(s->frame->image, *s->part, kTeachMarginPx);
      c.plan.aligned_part_px = {s->part->centre_px.x, s->part->centre_px.y};
      if (!c.plan.restarted) {
        // The part still lies where it lay (only the stage and the tips moved): its position
        // now is the start of the placement, and this frame the substrate's reference, so the
        // alignment's long stage travel adds no registration error to the placement.
        c.plan.restarted = true;
        c.plan.substrate_ref = as_float(*s->frame);
        c.plan.substrate_ref_offset_px = {0, 0};
        c.plan.substrate_last_px = {0, 0};
        auto p0 = average_part(c, c.plan.aligned_part_px);
        if (!p0) return p0.error();
        c.plan.part0_px = *p0;
      }
      c.plan.aligned_tips_x_px = s->tips->centre_px.x;
      const auto& t = *s->tips;
      c.plan.jaw_angle_deg = fold_square_deg(
          std::atan2(t.right_tip_px.y - t.left_tip_px.y, t.right_tip_px.x - t.left_tip_px.x) * 180 /
          M_PI);
      c.plan.part_contrast =
          grip_contrast(c.plan.aligned_part_px, c.params().part_size_um, *s, c.plan.substrate_roi);
      if (std::abs(c.plan.part_contrast) < 1)
        return c.fail("the part does not stand out of the substrate between the jaws");
      return {};
    }
    Vector2d move(0, -kAlignGain * e[1]);
    if (move.norm() > kAlignStepPx) move *= kAlignStepPx / move.norm();
    const Vector2d before = c.stage_voltage();
    if (auto st = c.stage_v(before + Jinv * move)) return st;
    near += c.cal.stage_px_per_v * (c.stage_voltage() - before);
    if (auto st = c.manip_px(Vector2d(kAlignGain * e[0], 0))) return st;
  }
  return c.fail(
      fmt::format("did not converge to {} um within {} iterations", kAlignTolUm, kAlignMaxIter));
}

/// A descent in chunks with a force reading after each: an early contact (a depth measured too
/// deep) stops it within one chunk, far under the limit. Returns true on contact.
core::Result<bool> descend_watching(Cell& c, double um) {
  auto f0 = c.force();
  if (!f0) return f0.error();
  for (double done = 0; done < um - 1e-9; done += kChunkUm) {
    if (auto st = c.z_um(std::min(kChunkUm, um - done))) return st;
    auto f = c.force();
    if (!f) return f.error();
    if (*f - *f0 > kContactUn) return true;
  }
  return false;
}

/// The fingers touch the substrate: up to the grip height.
core::Status at_grip_height(Cell& c, double last_um) {
  if (auto st = c.z_um(-kGripHeightUm)) return st;
  c.progress(fmt::format("approach: contact {:.1f} um into the last descent; tips {:.1f} um "
                         "above the substrate",
                         last_um, kGripHeightUm),
             nullptr, {{"dz_um", kGripHeightUm}});
  return {};
}

core::Status approach(Cell& c) {
  auto s = c.look(true);
  if (!s) return s.error();
  if (!s->part) return c.fail("part lost before the approach");
  double guess = kFirstGuessUm;
  const double margin = c.params().approach_margin_um;
  double last_descent_um = 0;
  for (int cp = 0; cp < kMaxCheckpoints; ++cp) {
    auto d = measure_depth(c, *s, guess);
    if (!d) return d.error();
    if (!d->valid || d->dz_um < 0 || d->dz_um > kBlindCreepUm) {
      // No depth to trust: the force sensor alone guards the rest of the way down.
      c.progress("approach: depth from focus found no clear peaks; creeping with the force sensor",
                 &*s, {{"dz_um", kNaN}});
      guess = kBlindCreepUm;
      break;
    }
    // The lower of this measurement and what the last one leaves after the descent since: one
    // measurement that reads high does not send the tips down.
    const double dz = cp > 0 ? std::min(d->dz_um, guess - last_descent_um) : d->dz_um;
    guess = std::max(0.0, dz);
    const double room = dz - d->uncertainty_um - margin;
    c.progress(fmt::format("approach: checkpoint {}, depth {:.1f} +- {:.1f} um", cp + 1, d->dz_um,
                           d->uncertainty_um),
               &*s, {{"dz_um", d->dz_um}, {"z_um_per_step", c.cal.z_um_per_step}});
    if (room < kCreepZoneUm) break;
    // The first descent is short: one measurement alone may read deep.
    last_descent_um = (cp == 0 ? kFirstDescent : kDescent) * room;
    auto contact = descend_watching(c, last_descent_um);
    if (!contact) return contact.error();
    if (*contact) return at_grip_height(c, last_descent_um);
    s = c.look(true);
    if (!s) return s.error();
    if (!s->part) return c.fail("part lost during the descent");
  }
  // The creep may not pass the last measured depth plus the margin without a new measurement.
  // Each stretch goes at most the last measured depth plus the margin (at least kMinStretchUm),
  // then a fresh measurement; kBlindCreepUm in all.
  for (double total = 0; total < kBlindCreepUm;) {
    const double stretch = std::max(kMinStretchUm, guess + margin);
    auto crept = creep_to_contact(c, stretch, "approach");
    if (!crept) return crept.error();
    if (std::isfinite(*crept)) return at_grip_height(c, *crept);
    total += stretch;
    auto d = measure_depth(c, *s, std::max(guess, kMinStretchUm));
    if (!d) return d.error();
    guess = d->valid && d->dz_um >= 0 ? d->dz_um : kMinStretchUm;
    c.progress(fmt::format("approach: {:.1f} um crept, depth {:.1f} um", total, d->dz_um), &*s,
               {{"dz_um", d->dz_um}});
  }
  return c.fail(fmt::format("no contact with the substrate after {} um of creep", kBlindCreepUm));
}

}  // namespace semservo::tasks::handling
