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
constexpr int kAlignMaxIter = 40;
constexpr double kAlignGain = 0.8;
constexpr int kFocusSamples = 13;
constexpr int kMaxCheckpoints = 8;
constexpr double kCreepZoneUm = 4;    ///< below this much room the approach creeps
constexpr double kCreepStepUm = 0.1;  ///< one force reading per step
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
};

cv::Rect part_roi(const Scene& s) {
  const cv::Rect b = s.part->box;
  const int g = std::max(3, b.width / 2);
  return cv::Rect(b.x - g, b.y - g, b.width + 2 * g, b.height + 2 * g) &
         cv::Rect({0, 0}, s.frame->image.size());
}

/// Depth from focus: a sweep of the fine WD across both objects, the sharpness peak of the part
/// and of the finger tips; refocuses on the part (the checkpoint) before returning.
core::Result<Depth> measure_depth(Cell& c, const Scene& s, double dz_guess_um) {
  const auto& h = s.frame->header;
  const double wd0 = h.wd_mm;
  const double dof_um = vision::depth_of_focus_um(s.pixel_um, h.aperture_um, wd0);
  const double span_um = std::max(dz_guess_um, 5.0) + std::max(dof_um, 20.0);
  const double centre = wd0 - 0.5 * dz_guess_um * 1e-3;
  const cv::Rect roi_part = part_roi(s);
  const cv::Rect roi_tips = s.tips->left_box | s.tips->right_box;
  Curve part, tips;
  for (int k = 0; k < kFocusSamples; ++k) {
    const double wd = centre + span_um * 1e-3 * (k / (kFocusSamples - 1.0) - 0.5);
    if (auto st = c.set_wd_mm(wd)) return st;
    auto f = c.fresh_frame();
    if (!f) return f.error();
    const auto fn = vision::SharpnessFunction::normalized_variance;
    part.wd.push_back(wd), tips.wd.push_back(wd);
    part.s.push_back(vision::sharpness((*f)->image, fn, roi_part));
    tips.s.push_back(vision::sharpness((*f)->image, fn, roi_tips & roi_tips));
  }
  Depth d;
  d.wd_part_mm = part.peak_wd();
  const double wd_tips = tips.peak_wd();
  d.dz_um = (d.wd_part_mm - wd_tips) * 1e3;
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

/// From the tips' centre into the gap along the fingers (where a part is held), unit px.
Vector2d inward(const vision::FingerTips& t) {
  const auto mid = [](const cv::Rect& b) {
    return Vector2d(b.x + 0.5 * b.width, b.y + 0.5 * b.height);
  };
  const Vector2d across =
      Vector2d(t.right_tip_px.x - t.left_tip_px.x, t.right_tip_px.y - t.left_tip_px.y);
  Vector2d d = 0.5 * (mid(t.left_box) + mid(t.right_box)) - Vector2d(t.centre_px.x, t.centre_px.y);
  if (across.norm() > 1e-9) d -= d.dot(across.normalized()) * across.normalized();
  return d.norm() > 1e-9 ? Vector2d(d.normalized()) : Vector2d(0, 1);
}

core::Status align(Cell& c) {
  Vector2d near = c.plan.part0_px;
  for (int it = 0; it < kAlignMaxIter; ++it) {
    auto s = c.look(true, near);
    if (!s) return s.error();
    if (!s->part) return c.fail("part lost while aligning");
    near = {s->part->centre_px.x, s->part->centre_px.y};
    // The part's centre half a side inside the gap, so the jaws close on all of it.
    const Vector2d e =
        s->rel_px() - inward(*s->tips) * (0.5 * c.params().part_size_um / s->pixel_um);
    const double e_um = e.norm() * s->pixel_um;
    c.progress(fmt::format("align: part-minus-tips {:.2f} um", e_um), &*s, {{"error_um", e_um}});
    if (e_um < kAlignTolUm) return {};
    if (auto st = c.manip_px(kAlignGain * e)) return st;
  }
  return c.fail(
      fmt::format("did not converge to {} um within {} iterations", kAlignTolUm, kAlignMaxIter));
}

/// Refines the z step from two depth measurements around a commanded descent.
void refine_z_step(Calibration& cal, double commanded_um, double observed_um) {
  if (!(commanded_um > 2)) return;
  const double r = observed_um / commanded_um;
  if (r > 0.3 && r < 3) cal.z_um_per_step *= r;
}

core::Status approach(Cell& c) {
  auto s = c.look(true, c.plan.part0_px);
  if (!s) return s.error();
  if (!s->part) return c.fail("part lost before the approach");
  double guess = 60;
  const double margin = c.params().approach_margin_um;
  double last_descent_um = 0;
  for (int cp = 0; cp < kMaxCheckpoints; ++cp) {
    auto d = measure_depth(c, *s, guess);
    if (!d) return d.error();
    if (cp > 0) refine_z_step(c.cal, last_descent_um, guess - d->dz_um);
    guess = std::max(0.0, d->dz_um);
    const double room = d->dz_um - d->uncertainty_um - margin;
    c.progress(fmt::format("approach: checkpoint {}, depth {:.1f} +- {:.1f} um", cp + 1, d->dz_um,
                           d->uncertainty_um),
               &*s, {{"dz_um", d->dz_um}, {"z_um_per_step", c.cal.z_um_per_step}});
    if (room < kCreepZoneUm) break;
    last_descent_um = 0.7 * room;
    if (auto st = c.z_um(last_descent_um)) return st;
    s = c.look(true, {s->part->centre_px.x, s->part->centre_px.y});
    if (!s) return s.error();
    if (!s->part) return c.fail("part lost during the descent");
  }
  // The creep may not pass the last measured depth plus the margin without a new measurement.
  for (int cp = 0; cp < 3; ++cp) {
    auto crept = creep_to_contact(c, guess + margin, "approach");
    if (!crept) return crept.error();
    if (std::isfinite(*crept)) {
      if (auto st = c.z_um(-kGripHeightUm)) return st;
      c.progress(fmt::format("approach: contact after {:.1f} um of creep; tips {:.1f} um above "
                             "the substrate",
                             *crept, kGripHeightUm),
                 nullptr, {{"dz_um", -kGripHeightUm}});
      return {};
    }
    auto d = measure_depth(c, *s, guess);
    if (!d) return d.error();
    guess = std::max(0.0, d->dz_um);
  }
  return c.fail(
      "no contact with the substrate: the force did not rise while creeping below "
      "the measured depth");
}

}  // namespace semservo::tasks::handling
