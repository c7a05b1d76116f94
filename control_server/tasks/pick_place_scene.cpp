// What pick-and-place sees: the finger tips and the part in a fresh frame, the substrate's
// displacement (phase correlation on a region clear of the gripper and the part), and phase a,
// locate, with the calibration of the manipulator and the stage in image pixels.
#include <algorithm>
#include <cmath>

#include <fmt/format.h>
#include <opencv2/imgproc.hpp>

#include "pick_place.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/io/rect.hpp"

namespace semservo::tasks::handling {

using core::Errc;
using core::Error;

namespace {

/// Calibration moves: the tips and the substrate move by about this many pixels.
constexpr double kCalMovePx = 8;
constexpr double kNominalStepUm = 0.05;  ///< MM3A x/y coarse step, only to size the test move
constexpr double kCalStageV = 8;
constexpr double kMinMatchScore = 0.4;  ///< fingers beside the held part lower the match
constexpr int kStartFrames = 4;
/// The reference is renewed when the substrate has moved past this share of its region along
/// either axis (what the two frames share shrinks by as much).
constexpr double kRereferenceShare = 0.5;
/// The smallest shared region that is phase-correlated (px, each side).
constexpr int kMinSharedPx = 32;
constexpr double kRoomV = 4;         ///< kept from either end of the stage's range
constexpr double kRefineAxisV = 20;  ///< a make-room move this long refines its axis
constexpr double kRoomStepV = 8;     ///< stage steps while making room (the part followed)

std::optional<vision::PartPose> nearest(const std::vector<vision::PartPose>& parts,
                                        const Vector2d& p) {
  std::optional<vision::PartPose> best;
  double best_d = 1e300;
  for (const auto& q : parts) {
    const double d = std::hypot(q.centre_px.x - p[0], q.centre_px.y - p[1]);
    if (d < best_d) best_d = d, best = q;
  }
  return best;
}

cv::Rect grown(cv::Rect r, int g, cv::Size bounds) {
  r = cv::Rect(r.x - g, r.y - g, r.width + 2 * g, r.height + 2 * g);
  return r & cv::Rect({0, 0}, bounds);
}

}  // namespace

cv::Mat as_float(const core::Frame& f) {
  cv::Mat m;
  f.image.convertTo(m, CV_32F);
  return m;
}

cv::Mat Cell::gripper_mask(const Scene& s, int grow_px) const {
  const cv::Size sz = s.frame->image.size();
  cv::Mat m = cv::Mat::zeros(sz, CV_8U);
  if (!s.tips) return m;
  if (s.tips_seen && !s.tips->mask.empty() && s.tips->mask.size() == sz) return s.tips->mask;
  for (const cv::Rect& b : {s.tips->left_box, s.tips->right_box}) m(grown(b, grow_px, sz)) = 255;
  return m;
}

core::Result<Scene> Cell::look(bool with_part, Vector2d near_px) {
  auto f = fresh_frame();
  if (!f) return f.error();
  Scene& s = last_scene_;
  s = Scene{};
  s.frame = *f;
  s.pixel_um = s.frame->header.pixel_size_nm * 1e-3;
  if (!(s.pixel_um > 0)) return fail("the frame carries no pixel size");
  s.tips = vision::find_finger_tips(s.frame->image);
  s.tips_seen = s.tips.has_value();
  if (!s.tips && tips_may_hide_) s.tips = last_tips_;
  if (!s.tips) return fail("the finger tips are not both in view; motion stopped");
  last_tips_ = s.tips;
  if (!with_part) return s;
  if (!std::isfinite(near_px[0])) near_px = {s.tips->centre_px.x, s.tips->centre_px.y};
  // Held between closed jaws, the part merges with the fingers for segmentation: the template
  // taught at the end of the alignment follows it (or the operator's own template, always).
  const auto& templ = tips_may_hide_ && plan.held_templ ? plan.held_templ : plan.templ;
  if (templ) {
    const int r = static_cast<int>(std::ceil(2 * p_.part_size_um / s.pixel_um));
    const cv::Rect search = grown(
        cv::Rect(static_cast<int>(near_px[0]) - r, static_cast<int>(near_px[1]) - r, 2 * r, 2 * r),
        0, s.frame->image.size());
    s.part = vision::match_part(s.frame->image, *templ, search, 15, kMinMatchScore);
    if (s.part || tips_may_hide_) return s;
  }
  const auto parts =
      vision::find_parts(s.frame->image, p_.part_size_um / s.pixel_um, gripper_mask(s, 1));
  s.part = nearest(parts, near_px);
  return s;
}

std::optional<Vector2d> substrate_shift(const cv::Mat& ref, const cv::Mat& cur, cv::Rect roi,
                                        std::string* why) {
  vision::PhaseCorrelationOptions o;
  o.measure_plans = false;  // the region changes from run to run: no plan worth measuring
  vision::PhaseCorrelator pc(o);
  const auto r = pc.estimate(ref, cur, roi);
  if (!r.ok) {
    if (why) *why = r.reason;
    return std::nullopt;
  }
  return Vector2d(r.dx_px, r.dy_px);
}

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

cv::Rect substrate_roi(const Scene& s, double margin_px, const std::vector<cv::Rect>& extra) {
  const cv::Size sz = s.frame->image.size();
  const int m = static_cast<int>(std::ceil(margin_px));
  std::vector<cv::Rect> out;  // what the region must not touch, grown by the margin
  // The fingers as bands across the field (the manipulator moves them sideways) reaching the
  // border they come from (their boxes may cover only the tips).
  if (s.tips) {
    const Vector2d in = inward(*s.tips);
    for (const cv::Rect& b : {s.tips->left_box, s.tips->right_box}) {
      if (std::abs(in[1]) >= std::abs(in[0]))
        out.push_back(in[1] > 0 ? cv::Rect(0, b.y, sz.width, sz.height - b.y)
                                : cv::Rect(0, 0, sz.width, b.y + b.height));
      else
        out.push_back(in[0] > 0 ? cv::Rect(b.x, 0, sz.width - b.x, sz.height)
                                : cv::Rect(0, 0, b.x + b.width, sz.height));
    }
  }
  if (s.part) out.push_back(s.part->box);
  out.insert(out.end(), extra.begin(), extra.end());
  std::vector<int> xs{0, sz.width}, ys{0, sz.height};
  for (cv::Rect& r : out) {
    r = grown(r, m, sz);
    xs.insert(xs.end(), {r.x, r.x + r.width});
    ys.insert(ys.end(), {r.y, r.y + r.height});
  }
  // The largest rectangle between these edges that touches none of them (few edges: exhaustive).
  cv::Rect best;
  for (int x0 : xs)
    for (int x1 : xs)
      for (int y0 : ys)
        for (int y1 : ys) {
          const cv::Rect c(x0, y0, x1 - x0, y1 - y0);
          if (std::min(c.width, c.height) < 32 || c.area() <= best.area()) continue;
          if (std::none_of(out.begin(), out.end(),
                           [&](const cv::Rect& r) { return (r & c).area() > 0; }))
            best = c;
        }
  return best;
}

/// Substrate displacement of `s` since the start. The reference's region is compared with the
/// current frame's region moved by the last displacement (whole pixels), both cropped to what the
/// two share, so one reference serves however far the substrate went and no re-reference chains
/// its error into the result. Only when the shared part grows too small is the reference renewed.
core::Result<Vector2d> substrate_now(Cell& c, const Scene& s) {
  auto& P = c.plan;
  const cv::Mat cur = as_float(*s.frame);
  const Vector2d guess = P.substrate_last_px - P.substrate_ref_offset_px;
  const cv::Point shift(static_cast<int>(std::lround(guess[0])),
                        static_cast<int>(std::lround(guess[1])));
  const cv::Rect shared = P.substrate_roi & (P.substrate_roi - shift);
  std::string why = "no substrate left in common with the reference";
  std::optional<Vector2d> d;
  if (std::min(shared.width, shared.height) >= kMinSharedPx) {
    const cv::Mat a = P.substrate_ref(shared), b = cur(shared + shift);
    d = substrate_shift(a, b, cv::Rect({0, 0}, a.size()), &why);
    if (d) *d += Vector2d(shift.x, shift.y);
  }
  if (!d) return c.fail("substrate displacement not measured: " + why);
  const Vector2d total = P.substrate_ref_offset_px + *d;
  P.substrate_last_px = total;
  if (std::abs((*d)[0]) > kRereferenceShare * P.substrate_roi.width ||
      std::abs((*d)[1]) > kRereferenceShare * P.substrate_roi.height) {
    P.substrate_ref = cur;
    P.substrate_ref_offset_px = total;
  }
  return total;
}

double grip_contrast(const Vector2d& centre_px, double part_size_um, const Scene& s,
                     const cv::Rect& substrate) {
  const double half = 0.3 * part_size_um / s.pixel_um;
  const cv::Rect core = cv::Rect(static_cast<int>(std::lround(centre_px[0] - half)),
                                 static_cast<int>(std::lround(centre_px[1] - half)),
                                 static_cast<int>(std::lround(2 * half)) + 1,
                                 static_cast<int>(std::lround(2 * half)) + 1) &
                        cv::Rect({0, 0}, s.frame->image.size());
  if (core.area() == 0 || substrate.area() == 0) return 0;
  return cv::mean(s.frame->image(core))[0] - cv::mean(s.frame->image(substrate))[0];
}

Vector2d px_to_stage_um(const Calibration& cal, const Vector2d& px) {
  return cal.stage_px_per_um.inverse() * px;
}

double fold_square_deg(double a) {
  a = std::fmod(a, 90.0);
  if (a > 45) a -= 90;
  if (a <= -45) a += 90;
  return a;
}

double stage_angle_deg(const Calibration& cal, double image_angle_deg) {
  const Vector2d ux = cal.stage_px_per_um.col(0);
  const double axis_deg = std::atan2(ux[1], ux[0]) * 180 / M_PI;
  const double sense = cal.stage_px_per_um.determinant() < 0 ? -1.0 : 1.0;
  return fold_square_deg(sense * (image_angle_deg - axis_deg));
}

namespace {

core::Status load_template(Cell& c) {
  if (c.params().part_template.empty()) return {};
  auto img = io::read_image(c.params().part_template);
  if (!img) return c.fail("part_template: " + img.error().message());
  vision::PartTemplate t;
  img->convertTo(t.image, CV_32F);
  t.image -= cv::mean(t.image)[0];
  c.plan.templ = t;
  return {};
}

/// The part to pick: inside part_roi when given, else the one nearest the finger tips.
core::Result<Scene> find_part(Cell& c) {
  auto roi = io::parse_rect(c.params().part_roi, "part_roi");
  if (!roi) return c.fail(roi.error().message());
  Vector2d near{kNaN, kNaN};
  if (roi->area() > 0) near = {roi->x + 0.5 * roi->width, roi->y + 0.5 * roi->height};
  auto s = c.look(true, near);
  if (!s) return s.error();
  if (!s->part) return c.fail("no part found near the finger tips (segmentation found none)");
  if (roi->area() > 0 && !roi->contains(cv::Point(s->part->centre_px)))
    return c.fail(fmt::format("no part inside part_roi {}", c.params().part_roi));
  return s;
}

/// Manipulator steps -> image px: the tips' displacement after a small move of each axis.
core::Status calibrate_manipulator(Cell& c, const Scene& s0) {
  const long n = std::max(20L, std::lround(kCalMovePx * s0.pixel_um / kNominalStepUm));
  Vector2d before(s0.tips->centre_px.x, s0.tips->centre_px.y);
  for (int a = 0; a < 2; ++a) {
    if (auto st = c.manip_steps(a, n)) return st;
    auto s = c.look(false);
    if (!s) return s.error();
    const Vector2d after(s->tips->centre_px.x, s->tips->centre_px.y);
    c.cal.manip_px_per_step.col(a) = (after - before) / static_cast<double>(n);
    before = after;
  }
  const double det = c.cal.manip_px_per_step.determinant();
  if (!(std::abs(det) > 1e-8))
    return c.fail(
        fmt::format("calibration: the tips did not move with the manipulator ({} steps "
                    "per axis moved them by less than a pixel): is it stalled?",
                    n));
  return {};
}

/// Stage volts -> image px by phase correlation of the substrate, the gripper and part masked.
core::Status calibrate_stage(Cell& c, const Scene& s0) {
  const cv::Rect roi = substrate_roi(s0, kCalMovePx + 4);
  if (roi.area() == 0) return c.fail("calibration: no substrate in view clear of the gripper");
  const cv::Rect& lb = s0.tips->left_box;
  const cv::Rect& rb = s0.tips->right_box;
  c.progress("locate: stage calibration region", &s0,
             {{"roi_x", roi.x},
              {"roi_y", roi.y},
              {"roi_w", roi.width},
              {"roi_h", roi.height},
              {"left_box_y", lb.y},
              {"left_box_h", lb.height},
              {"right_box_y", rb.y},
              {"right_box_h", rb.height}});
  cv::Mat ref = as_float(*s0.frame);
  const Vector2d v0 = c.stage_voltage();
  for (int a = 0; a < 2; ++a) {
    Vector2d v = c.stage_voltage();
    v[a] += kCalStageV;
    if (auto st = c.stage_v(v)) return st;
    auto s = c.look(false);
    if (!s) return s.error();
    std::string why;
    auto d = substrate_shift(ref, as_float(*s->frame), roi, &why);
    if (!d) return c.fail("calibration: stage move not measured: " + why);
    c.cal.stage_px_per_v.col(a) = *d / (c.stage_voltage()[a] - v0[a] + 1e-12);
    ref = as_float(*s->frame);
  }
  if (!(std::abs(c.cal.stage_px_per_v.determinant()) > 1e-6))
    return c.fail("calibration: the substrate did not move with the stage");
  for (int a = 0; a < 2; ++a)
    c.cal.stage_px_per_um.col(a) = c.cal.stage_px_per_v.col(a).normalized() / s0.pixel_um;
  return {};
}

}  // namespace

/// Stage volts that the alignment (the part brought to the tips along y by the stage) and the
/// carry (the substrate moved by -target) will add, from the calibration.
Vector2d planned_stage_v(const Cell& c, const Scene& s) {
  const Matrix2d Jinv = c.cal.stage_px_per_v.inverse();
  const Vector2d rel = s.rel_px();
  const Vector2d align = Jinv * Vector2d(0, -rel[1]);
  const auto& p = c.params();
  const Vector2d carry =
      Jinv * (-(c.cal.stage_px_per_um * Vector2d(p.target_dx_um, p.target_dy_um)));
  return align + carry;
}

/// Moves the stage so that the alignment and the carry stay inside its range (it may start at
/// one end of it); returns the part's predicted image position after the move.
core::Result<Vector2d> make_room(Cell& c, const Scene& s) {
  const Vector2d plan = planned_stage_v(c, s);
  Vector2d v = c.stage_voltage();
  for (int a = 0; a < 2; ++a) {
    const auto [lo, hi] = c.stage_range_v(a);
    const double end = v[a] + plan[a];
    if (end < lo + kRoomV) v[a] += lo + kRoomV - end;
    if (end > hi - kRoomV) v[a] -= end - (hi - kRoomV);
    v[a] = std::clamp(v[a], lo, hi);
  }
  const Vector2d dv = v - c.stage_voltage();
  Vector2d part(s.part->centre_px.x, s.part->centre_px.y);
  // In steps the part (and the substrate) can be followed through; the substrate's whole
  // displacement refines the direction of the axis that moved most (the calibration's 8 V
  // moved it 4 px: its direction to a degree or two, 0.7 um across a 20 um carry).
  const int n = static_cast<int>(std::ceil(dv.cwiseAbs().maxCoeff() / kRoomStepV));
  const cv::Rect roi = substrate_roi(s, 6);
  cv::Mat prev = as_float(*s.frame);
  Vector2d moved(0, 0);
  bool measured = roi.area() > 0;
  for (int k = 0; k < n; ++k) {
    const Vector2d before = c.stage_voltage();
    if (auto st = c.stage_v(before + dv / n)) return st;
    part += c.cal.stage_px_per_v * (c.stage_voltage() - before);
    auto t = c.look(true, part);
    if (!t) return t.error();
    if (!t->part) return c.fail("the part was lost while the stage made room for the carry");
    part = {t->part->centre_px.x, t->part->centre_px.y};
    const cv::Mat cur = as_float(*t->frame);
    auto d = measured ? substrate_shift(prev, cur, roi, nullptr) : std::nullopt;
    measured = measured && d.has_value();
    if (d) moved += *d;
    prev = cur;
  }
  const int a = std::abs(dv[0]) >= std::abs(dv[1]) ? 0 : 1;
  if (measured && std::abs(dv[a]) > kRefineAxisV && std::abs(dv[1 - a]) < 1e-6) {
    c.cal.stage_px_per_um.col(a) =
        moved.normalized() * (std::signbit(dv[a]) ? -1.0 : 1.0) / s.pixel_um;
    c.progress("locate: stage axis direction refined on the move", &s,
               {{"axis", a}, {"moved_px", moved.norm()}});
  }
  return part;
}

core::Status locate(Cell& c) {
  if (auto st = load_template(c)) return st;
  auto s = find_part(c);
  if (!s) return s.error();
  c.progress("locate: part and finger tips found; calibrating", &*s);
  if (auto st = calibrate_manipulator(c, *s)) return st;
  if (auto st = calibrate_stage(c, *s)) return st;
  const Vector2d moved = c.cal.stage_px_per_v * Vector2d(kCalStageV, kCalStageV);
  auto now = c.look(true, {s->part->centre_px.x + moved[0], s->part->centre_px.y + moved[1]});
  if (!now) return now.error();
  if (!now->part) return c.fail("the part was lost after the calibration moves");
  auto near = make_room(c, *now);
  if (!near) return near.error();
  // The start: every displacement is measured from this frame.
  auto start = c.look(true, *near);
  if (!start) return start.error();
  if (!start->part) return c.fail("the part was lost after the stage moves");
  c.plan.part0 = *start->part;
  c.plan.part0_px = {start->part->centre_px.x, start->part->centre_px.y};
  c.plan.part_width_um =
      std::min(start->part->size_px.width, start->part->size_px.height) * start->pixel_um;
  c.plan.substrate_ref = as_float(*start->frame);
  c.plan.substrate_ref_offset_px = c.plan.substrate_last_px = {0, 0};
  c.plan.substrate_roi = substrate_roi(*start, 6);
  if (c.plan.substrate_roi.area() == 0) return c.fail("no substrate in view clear of the gripper");
  c.plan.start_part_box = start->part->box;
  // The start position averaged over a few frames (the substrate followed: the stage creeps).
  Vector2d sum = c.plan.part0_px;
  for (int k = 1; k < kStartFrames; ++k) {
    auto t = c.look(true, c.plan.part0_px);
    if (!t) return t.error();
    if (!t->part) return c.fail("the part was lost at the start");
    auto D = substrate_now(c, *t);
    if (!D) return D.error();
    sum += Vector2d(t->part->centre_px.x, t->part->centre_px.y) - *D;
  }
  c.plan.part0_px = sum / kStartFrames;
  c.plan.start_tips = start->tips;
  const Matrix2d& M = c.cal.manip_px_per_step;
  const Matrix2d& S = c.cal.stage_px_per_v;
  c.progress("locate: calibrated", &*start,
             {{"manip_xx_px_per_step", M(0, 0)},
              {"manip_yy_px_per_step", M(1, 1)},
              {"stage_xx_px_per_v", S(0, 0)},
              {"stage_yy_px_per_v", S(1, 1)},
              {"part_width_um", c.plan.part_width_um},
              {"substrate_roi_x", c.plan.substrate_roi.x},
              {"substrate_roi_y", c.plan.substrate_roi.y},
              {"substrate_roi_w", c.plan.substrate_roi.width},
              {"substrate_roi_h", c.plan.substrate_roi.height}});
  return {};
}

}  // namespace semservo::tasks::handling
