// The part and finger locator on frames of the simulated SEM ("gripper_over_parts": 6 um
// silicon parts on a textured substrate, the FT-G32's fingers 50 um above them), 512 x 512 at
// 360 ns (SNR about 0-10 dB), 500x (0.42 um pixels: a part is 14 px, 0.5 um is 1.2 px).
// Truth: the World's height map at 3x the resolution (parts: their top at 2.5 um; fingers:
// the gripper's height), its centroids and edge directions, and the gripper's geometry.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <memory>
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

// Every part clear of the fingers and at least a side from the frame's edge is found, nothing
// else once the fingers are masked (FingerTips::mask); centres 0.25 px RMS and within 0.75 px
// (0.32 um, inside the task's 0.5 um; the worst is a part a few px from a finger's rim),
// angles 1.5 deg RMS and 4 deg at most in one frame at -2.5 dB (noise-free: 0.5 deg RMS).
TEST_CASE("find_parts on simulator frames: every part, centre 0.25 px RMS, angle 1.5 deg RMS",
          "[unit][vision][sim]") {
  int truth_n = 0, found_n = 0, false_n = 0;
  double max_c = 0, sum_sq = 0, max_a = 0, sum_sq_a = 0, snr_lo = 1e9, snr_hi = -1e9;
  for (const std::uint64_t seed : {1, 2, 3}) {
    auto w = make_world(seed, kSize, 0.05);
    set(*w, "focus_step", std::round(w->truth().best_focus_step));
    const cv::Mat img = acquire(*w);
    const sim::Truth tr = w->truth();
    snr_lo = std::min(snr_lo, tr.snr_db), snr_hi = std::max(snr_hi, tr.snr_db);
    const double side = 6.0 / (tr.pixel_size_nm * 1e-3);
    const auto tips = vision::find_finger_tips(img);
    REQUIRE(tips);
    const auto found = vision::find_parts(img, side, tips->mask);
    auto fine = make_world(seed, kSize * kFine, 0.05);
    std::vector<TruthPart> truth;
    const std::vector<TruthPart> all = truth_parts(fine->true_height_map_um(), 2.5);
    for (const TruthPart& t : all) {
      const cv::Point2d c = t.centre_px;
      if (c.x >= side && c.y >= side && c.x <= kSize - side && c.y <= kSize - side &&
          tips->mask.at<uchar>(static_cast<int>(c.y), static_cast<int>(c.x)) == 0)
        truth.push_back(t);
    }
    std::vector<bool> used(found.size(), false);
    for (const TruthPart& t : truth) {
      ++truth_n;
      int best = -1;
      double bd = 0.5 * side;
      for (std::size_t i = 0; i < found.size(); ++i) {
        const double d = cv::norm(found[i].centre_px - t.centre_px);
        if (!used[i] && d < bd) bd = d, best = static_cast<int>(i);
      }
      INFO("seed " << seed << ": part at " << t.centre_px);
      CHECK(best >= 0);
      if (best < 0) continue;
      CHECK(bd <= 0.75);
      used[static_cast<std::size_t>(best)] = true;
      ++found_n;
      const double da =
          angle_diff_deg(found[static_cast<std::size_t>(best)].angle_deg, t.angle_deg);
      max_c = std::max(max_c, bd), sum_sq += bd * bd;
      max_a = std::max(max_a, std::abs(da)), sum_sq_a += da * da;
    }
    // A part the truth leaves out (near the frame's edge, against a finger) is no false one.
    for (std::size_t i = 0; i < found.size(); ++i) {
      const cv::Point2d c = found[i].centre_px;
      const bool a_part = std::any_of(all.begin(), all.end(), [&](const TruthPart& t) {
        return cv::norm(t.centre_px - c) < 0.5 * side;
      });
      if (!used[i] && !a_part) {
        INFO("seed " << seed << ": false part at " << c);
        CHECK(false);
        ++false_n;
      }
    }
  }
  const double rms_c = std::sqrt(sum_sq / std::max(found_n, 1)),
               rms_a = std::sqrt(sum_sq_a / std::max(found_n, 1));
  WARN("simulator find_parts, 3 seeds, SNR "
       << snr_lo << " to " << snr_hi << " dB: found " << found_n << "/" << truth_n << ", false "
       << false_n << ", centre RMS " << rms_c << " max " << max_c << " px, angle RMS " << rms_a
       << " max " << max_a << " deg");
  CHECK(truth_n >= 60);
  CHECK(rms_c <= 0.25);
  CHECK(rms_a <= 1.5);
  CHECK(max_a <= 4.0);
}

/// The chamber-frame point (um) in the frame's pixels: the scan turns image axes by the image
/// rotation onto the chamber's (sim::World::true_height_map_um), pixel centres at i + 0.5 - W/2.
cv::Point2d chamber_to_px(double x_um, double y_um, const sim::Truth& t, int size) {
  const double th = t.image_rotation_deg * CV_PI / 180, p = t.pixel_size_nm * 1e-3;
  const double a = x_um * std::cos(th) + y_um * std::sin(th);
  const double b = -x_um * std::sin(th) + y_um * std::cos(th);
  return {a / p + 0.5 * size - 0.5, b / p + 0.5 * size - 0.5};
}

TEST_CASE("find_finger_tips on simulator frames: centre within 1 px, tips 1.5 px, gap, axis",
          "[unit][vision][sim]") {
  double max_tip = 0, max_gap = 0, max_axis = 0;
  for (const std::uint64_t seed : {1, 2})
    for (const bool focus_on_gripper : {false, true}) {
      auto w = make_world(seed, kSize, 0.05);
      const sim::Truth t0 = w->truth();
      // Focused on the parts (the fingers 50 um above are blurred), or on the fingers.
      const double wd_mm = w->config().specimen_wd_mm - (focus_on_gripper ? 0.05 : 0.0025);
      set(*w, "focus_step", std::round(w->focus_curve().step_for_wd(wd_mm)));
      (void)t0;
      const cv::Mat img = acquire(*w);
      const sim::Truth tr = w->truth();
      const auto tips = vision::find_finger_tips(img);
      INFO("seed " << seed << (focus_on_gripper ? ", gripper in focus" : ", parts in focus")
                   << ", SNR " << tr.snr_db << " dB");
      REQUIRE(tips);
      const double half = 0.5 * tr.gripper_opening_um;
      const cv::Point2d l = chamber_to_px(tr.gripper_um[0] - half, tr.gripper_um[1], tr, kSize);
      const cv::Point2d r = chamber_to_px(tr.gripper_um[0] + half, tr.gripper_um[1], tr, kSize);
      const double p = tr.pixel_size_nm * 1e-3;
      const double et = std::max(cv::norm(tips->left_tip_px - l), cv::norm(tips->right_tip_px - r));
      const double eg = std::abs(tips->gap_px - tr.gripper_opening_um / p);
      const double ea =
          std::abs(std::remainder(tips->axis_angle_deg - (-90.0 - tr.image_rotation_deg), 360.0));
      INFO("left " << tips->left_tip_px << " truth " << l << ", right " << tips->right_tip_px
                   << " truth " << r << ", gap " << tips->gap_px << ", axis "
                   << tips->axis_angle_deg);
      // The fingers' edge-effect rim (brighter just inside the edge) makes each edge read about
      // 0.7 px out from the finger: the gap about 1.5 px short, the centre not moved.
      CHECK(cv::norm(tips->centre_px - 0.5 * (l + r)) <= 1.0);
      CHECK(et <= 1.5);
      CHECK(eg <= 2.0);
      CHECK(ea <= 1.0);
      max_tip = std::max(max_tip, et), max_gap = std::max(max_gap, eg),
      max_axis = std::max(max_axis, ea);
    }
  WARN("simulator fingers, 4 frames: tip corner max " << max_tip << " px, gap max " << max_gap
                                                      << " px, axis max " << max_axis << " deg");
}
