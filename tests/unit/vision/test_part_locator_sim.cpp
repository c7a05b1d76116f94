// The part and finger locator on frames of the simulated SEM ("gripper_over_parts": 6 um
// silicon parts on a textured substrate, the FT-G32's fingers 50 um above them), 512 x 512 at
// 360 ns (SNR about 0-10 dB), 500x (0.42 um pixels: a part is 14 px, 0.5 um is 1.2 px).
// Truth: the World's height map at 3x the resolution (parts: their top at 2.5 um; fingers:
// the gripper's height), its centroids and edge directions, and the gripper's geometry.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <memory>
#include <ostream>
#include <stdexcept>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/vision/part_locator.hpp"

using namespace semservo;

namespace {

constexpr int kSize = 512;
constexpr double kMag = 500;
constexpr int kFine = 3;

void set(sim::World& w, const char* name, double v) {
  if (auto st = w.set_param(name, v))
    throw std::runtime_error(std::string("set ") + name + ": " + st.message());
}

std::shared_ptr<sim::World> make_world(std::uint64_t seed, int size, double gripper_height_mm) {
  sim::WorldConfig cfg;
  cfg.specimen = "gripper_over_parts";
  cfg.seed = seed;
  cfg.drift = "none";
  cfg.gripper_height_mm = gripper_height_mm;
  auto w = std::make_shared<sim::World>(cfg);
  set(*w, "width", size);
  set(*w, "height", size);
  set(*w, "magnification", kMag);
  set(*w, "dwell_ns", 360);
  return w;
}

struct TruthPart {
  cv::Point2d centre_px;
  double angle_deg = 0;
};

/// Parts from the fine height map, in the coarse frame's pixels; those cut by the frame's edge
/// or touching the fingers are left out (their visible centre is not their centre).
std::vector<TruthPart> truth_parts(const cv::Mat& fine_h, double part_top_um) {
  const cv::Mat part = (fine_h > part_top_um - 1) & (fine_h < part_top_um + 1);
  cv::Mat other = (fine_h > part_top_um + 1), near_other;
  cv::dilate(other, near_other, cv::getStructuringElement(cv::MORPH_RECT, {9, 9}));
  cv::Mat labels, stats, cents;
  const int n = cv::connectedComponentsWithStats(part, labels, stats, cents, 8, CV_32S);
  std::vector<TruthPart> out;
  for (int l = 1; l < n; ++l) {
    const cv::Rect bb(stats.at<int>(l, 0), stats.at<int>(l, 1), stats.at<int>(l, 2),
                      stats.at<int>(l, 3));
    if (bb.x <= 1 || bb.y <= 1 || bb.br().x >= fine_h.cols - 1 || bb.br().y >= fine_h.rows - 1)
      continue;
    const cv::Mat m = labels == l;
    if (cv::countNonZero(m & near_other) > 0) continue;
    if (stats.at<int>(l, cv::CC_STAT_AREA) < 100) continue;
    // Edge direction of the fine square: |grad|^2-weighted mean of 4 phi on the lightly
    // smoothed mask (at 3x the staircase of its outline averages out).
    cv::Mat mf, gx, gy;
    m.convertTo(mf, CV_32F, 1 / 255.0);
    cv::GaussianBlur(mf, mf, cv::Size(), 1.0);
    cv::Sobel(mf, gx, CV_32F, 1, 0, 3);
    cv::Sobel(mf, gy, CV_32F, 0, 1, 3);
    double sc = 0, ss = 0;
    const cv::Rect win = (bb + cv::Size(8, 8) - cv::Point(4, 4)) & cv::Rect(0, 0, mf.cols, mf.rows);
    for (int r = win.y; r < win.br().y; ++r)
      for (int c = win.x; c < win.br().x; ++c) {
        const double x = gx.at<float>(r, c), y = gy.at<float>(r, c), w = x * x + y * y;
        const double phi = std::atan2(y, x);
        sc += w * std::cos(4 * phi), ss += w * std::sin(4 * phi);
      }
    TruthPart t;
    t.centre_px = {(cents.at<double>(l, 0) + 0.5) / kFine - 0.5,
                   (cents.at<double>(l, 1) + 0.5) / kFine - 0.5};
    t.angle_deg = 0.25 * std::atan2(ss, sc) * 180 / CV_PI;
    out.push_back(t);
  }
  return out;
}

double angle_diff_deg(double a, double b) {
  double d = std::fmod(a - b, 90.0);
  if (d > 45) d -= 90;
  if (d <= -45) d += 90;
  return d;
}

cv::Mat acquire(sim::World& w) {
  auto f = w.acquire();
  if (!f) throw std::runtime_error("acquire: " + f.error().message());
  return (*f)->image.clone();
}

}  // namespace

struct PartStats {
  int truth = 0, found = 0, false_pos = 0, within_half_px = 0, within_half_um = 0;
  double max_c = 0, sum_sq_c = 0, max_a = 0, sum_sq_a = 0, snr_lo = 1e9, snr_hi = -1e9;
  double rms_c() const { return std::sqrt(sum_sq_c / std::max(found, 1)); }
  double rms_a() const { return std::sqrt(sum_sq_a / std::max(found, 1)); }
};

/// find_parts (fingers masked by FingerTips::mask) on one frame of seed `seed`, the gripper
/// `gripper_mm` over the substrate, focused on it or on the parts; truth: every part clear of
/// the fingers and at least a side from the frame's edge (a part the truth leaves out is no
/// false one either).
void evaluate_parts(std::uint64_t seed, double gripper_mm, bool focus_gripper, PartStats& st) {
  auto w = make_world(seed, kSize, gripper_mm);
  const double wd_mm = w->config().specimen_wd_mm - (focus_gripper ? gripper_mm : 0.0025);
  set(*w, "focus_step", std::round(w->focus_curve().step_for_wd(wd_mm)));
  const cv::Mat img = acquire(*w);
  const sim::Truth tr = w->truth();
  st.snr_lo = std::min(st.snr_lo, tr.snr_db), st.snr_hi = std::max(st.snr_hi, tr.snr_db);
  const double side = 6.0 / (tr.pixel_size_nm * 1e-3);
  const auto tips = vision::find_finger_tips(img);
  REQUIRE(tips);
  const auto found = vision::find_parts(img, side, tips->mask);
  auto fine = make_world(seed, kSize * kFine, gripper_mm);
  const std::vector<TruthPart> all = truth_parts(fine->true_height_map_um(), 2.5);
  std::vector<bool> used(found.size(), false);
  for (const TruthPart& t : all) {
    const cv::Point2d c = t.centre_px;
    if (c.x < side || c.y < side || c.x > kSize - side || c.y > kSize - side ||
        tips->mask.at<uchar>(static_cast<int>(c.y), static_cast<int>(c.x)) != 0)
      continue;
    ++st.truth;
    int best = -1;
    double bd = 0.5 * side;
    for (std::size_t i = 0; i < found.size(); ++i) {
      const double d = cv::norm(found[i].centre_px - c);
      if (!used[i] && d < bd) bd = d, best = static_cast<int>(i);
    }
    INFO("seed " << seed << ": part at " << c);
    CHECK(best >= 0);
    if (best < 0) continue;
    used[static_cast<std::size_t>(best)] = true;
    ++st.found;
    const double da = angle_diff_deg(found[static_cast<std::size_t>(best)].angle_deg, t.angle_deg);
    st.max_c = std::max(st.max_c, bd), st.sum_sq_c += bd * bd;
    st.within_half_px += bd <= 0.5;
    st.within_half_um += bd * tr.pixel_size_nm * 1e-3 <= 0.5;
    st.max_a = std::max(st.max_a, std::abs(da)), st.sum_sq_a += da * da;
  }
  for (std::size_t i = 0; i < found.size(); ++i) {
    const cv::Point2d c = found[i].centre_px;
    const bool a_part = std::any_of(all.begin(), all.end(), [&](const TruthPart& t) {
      return cv::norm(t.centre_px - c) < 0.5 * side;
    });
    if (!used[i] && !a_part) {
      INFO("seed " << seed << ": false part at " << c);
      CHECK(false);
      ++st.false_pos;
    }
  }
}

std::ostream& operator<<(std::ostream& o, const PartStats& st) {
  return o << "SNR " << st.snr_lo << " to " << st.snr_hi << " dB: found " << st.found << "/"
           << st.truth << ", false " << st.false_pos << ", centre RMS " << st.rms_c() << " max "
           << st.max_c << " px (" << st.within_half_px << " within 0.5 px, " << st.within_half_um
           << " within 0.5 um), angle RMS " << st.rms_a() << " max " << st.max_a << " deg";
}

// The gripper 50 um over the parts, the parts in focus. Every part found, nothing else;
// centres 0.25 px RMS and within 0.75 px (0.32 um, inside the task's 0.5 um; the worst is a
// part a few px from a finger's rim), angles 1.5 deg RMS and 4 deg at most in one frame at
// -2.5 dB (noise-free frames: 0.5 deg RMS).
TEST_CASE("find_parts on simulator frames, parts in focus: centre 0.25 px RMS, angle 1.5 deg",
          "[unit][vision][sim]") {
  PartStats st;
  for (const std::uint64_t seed : {1, 2, 3}) evaluate_parts(seed, 0.05, false, st);
  WARN("simulator find_parts, parts in focus, 3 frames, " << st);
  CHECK(st.truth >= 60);
  CHECK(st.found == st.truth);
  CHECK(st.rms_c() <= 0.25);
  CHECK(st.max_c <= 0.75);
  CHECK(st.rms_a() <= 1.5);
  CHECK(st.max_a <= 4.0);
}

// The gripper 300 um over the parts and in focus: the parts 2.5 depths of focus off, faint
// and soft. Still every part found and nothing else, 19 in 20 centres within the task's
// 0.5 um; the worst is off by 4.4 px (a faint part 10 px from a sharp finger's edge) and the
// angles are 3.3 deg RMS: parts are to be measured in focus.
TEST_CASE("find_parts on simulator frames, parts out of focus: found, 19 in 20 within 0.5 um",
          "[unit][vision][sim]") {
  PartStats st;
  for (const std::uint64_t seed : {4, 5}) evaluate_parts(seed, 0.3, true, st);
  WARN("simulator find_parts, parts 300 um out of focus, 2 frames, " << st);
  CHECK(st.truth >= 40);
  CHECK(st.found == st.truth);
  CHECK(st.within_half_um >= 0.95 * st.truth);
}

/// The chamber-frame point (um) in the frame's pixels: the scan turns image axes by the image
/// rotation onto the chamber's (sim::World::true_height_map_um), pixel centres at i + 0.5 - W/2.
cv::Point2d chamber_to_px(double x_um, double y_um, const sim::Truth& t, int size) {
  const double th = t.image_rotation_deg * CV_PI / 180, p = t.pixel_size_nm * 1e-3;
  const double a = x_um * std::cos(th) + y_um * std::sin(th);
  const double b = -x_um * std::sin(th) + y_um * std::cos(th);
  return {a / p + 0.5 * size - 0.5, b / p + 0.5 * size - 0.5};
}

struct TipStats {
  double max_centre = 0, max_tip = 0, max_gap = 0, max_axis = 0;
};

/// find_finger_tips on one frame against the gripper's geometry (inner corners at the tip
/// line, opening from the truth), the gripper `gripper_mm` up, focused on it or on the parts.
void evaluate_tips(std::uint64_t seed, double gripper_mm, bool focus_on_gripper, TipStats& st) {
  auto w = make_world(seed, kSize, gripper_mm);
  const double wd_mm = w->config().specimen_wd_mm - (focus_on_gripper ? gripper_mm : 0.0025);
  set(*w, "focus_step", std::round(w->focus_curve().step_for_wd(wd_mm)));
  const cv::Mat img = acquire(*w);
  const sim::Truth tr = w->truth();
  const auto tips = vision::find_finger_tips(img);
  INFO("seed " << seed << ", gripper " << gripper_mm << " mm up, "
               << (focus_on_gripper ? "gripper in focus" : "parts in focus") << ", SNR "
               << tr.snr_db << " dB");
  REQUIRE(tips);
  const double half = 0.5 * tr.gripper_opening_um;
  const cv::Point2d l = chamber_to_px(tr.gripper_um[0] - half, tr.gripper_um[1], tr, kSize);
  const cv::Point2d r = chamber_to_px(tr.gripper_um[0] + half, tr.gripper_um[1], tr, kSize);
  const double p = tr.pixel_size_nm * 1e-3;
  st.max_centre = std::max(st.max_centre, cv::norm(tips->centre_px - 0.5 * (l + r)));
  st.max_tip =
      std::max({st.max_tip, cv::norm(tips->left_tip_px - l), cv::norm(tips->right_tip_px - r)});
  st.max_gap = std::max(st.max_gap, std::abs(tips->gap_px - tr.gripper_opening_um / p));
  st.max_axis = std::max(
      st.max_axis,
      std::abs(std::remainder(tips->axis_angle_deg - (-90.0 - tr.image_rotation_deg), 360.0)));
  CHECK(tips->left_box.area() > 0);
  CHECK(tips->right_box.area() > 0);
}

std::ostream& operator<<(std::ostream& o, const TipStats& st) {
  return o << "centre max " << st.max_centre << " px, tip corners max " << st.max_tip
           << " px, gap max " << st.max_gap << " px, axis max " << st.max_axis << " deg";
}

// The gripper 50 um over the parts (inside the depth of focus, 121 um at 500x): the fingers'
// edge-effect rim (brighter just inside the edge) makes each edge read about 0.7 px out from
// the finger, so the gap reads about 1.5 px short; the centre does not move.
TEST_CASE("find_finger_tips on simulator frames, fingers sharp: centre 1 px, corners 1.5 px",
          "[unit][vision][sim]") {
  TipStats st;
  for (const std::uint64_t seed : {1, 2})
    for (const bool focus_on_gripper : {false, true})
      evaluate_tips(seed, 0.05, focus_on_gripper, st);
  WARN("simulator fingers 50 um up, 4 frames: " << st);
  CHECK(st.max_centre <= 1.0);
  CHECK(st.max_tip <= 1.5);
  CHECK(st.max_gap <= 2.0);
  CHECK(st.max_axis <= 1.0);
}

// The gripper 300 um over the parts, the parts in focus: the fingers blurred, their rim spread
// outwards (the gap reads about 3.5 px short), sharp parts lying against their inner edges.
// The centre between the tips, which the task aligns over the part, within 1.5 px (0.64 um
// against 12 um of clearance each side), the axis within 1.5 deg (1.0 measured; sharp fingers:
// 0.08 deg).
TEST_CASE("find_finger_tips on simulator frames, fingers out of focus: centre within 1.5 px",
          "[unit][vision][sim]") {
  TipStats st;
  for (const std::uint64_t seed : {1, 2}) evaluate_tips(seed, 0.3, false, st);
  TipStats focused;
  for (const std::uint64_t seed : {1, 2}) evaluate_tips(seed, 0.3, true, focused);
  WARN("simulator fingers 300 um up, 2 frames with the parts in focus: " << st
                                                                         << "; 2 frames with the "
                                                                            "fingers in focus: "
                                                                         << focused);
  CHECK(st.max_centre <= 1.5);
  CHECK(st.max_tip <= 4.0);
  CHECK(st.max_gap <= 4.0);
  CHECK(st.max_axis <= 1.5);
  CHECK(focused.max_centre <= 1.0);
  CHECK(focused.max_tip <= 1.5);
  CHECK(focused.max_axis <= 1.0);
}
