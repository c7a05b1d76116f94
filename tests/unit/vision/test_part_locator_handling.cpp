// The part and finger locator on the simulator's "handling" preset (issue L: 3 silicon parts
// 6 x 6 x 2.5 um before the FT-G32's finger tips, the gripper 60 um over the substrate, 500x,
// 512 x 512 at 360 ns), against its truth: the parts from the World's height map at 3x the
// resolution, the fingers from HandlingTruth (tips' centre and gap, chamber frame).
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/vision/part_locator.hpp"

using namespace semservo;

namespace {

constexpr int kSize = 512;
constexpr int kFine = 3;

void set(sim::World& w, const char* name, double v) {
  if (auto st = w.set_param(name, v))
    throw std::runtime_error(std::string("set ") + name + ": " + st.message());
}

std::shared_ptr<sim::World> handling_world(std::uint64_t seed, int size) {
  sim::WorldConfig cfg;
  cfg.specimen = "handling";
  cfg.seed = seed;
  cfg.drift = "none";
  auto w = std::make_shared<sim::World>(cfg);
  set(*w, "width", size);
  set(*w, "height", size);
  set(*w, "dwell_ns", 360);
  // The parts in focus (their top 2.5 um over the substrate).
  set(*w, "focus_step",
      std::round(w->focus_curve().step_for_wd(w->config().specimen_wd_mm - 0.0025)));
  return w;
}

double angle_diff_deg(double a, double b) {
  double d = std::fmod(a - b, 90.0);
  if (d > 45) d -= 90;
  if (d <= -45) d += 90;
  return d;
}

/// Parts in the fine height map (top 1.5-3.5 um), in the coarse frame's pixels: centroid and
/// edge direction (|grad|^2-weighted mean of 4 phi of the lightly smoothed mask).
std::vector<std::pair<cv::Point2d, double>> truth_parts(const cv::Mat& fine_h) {
  const cv::Mat part = (fine_h > 1.5) & (fine_h < 3.5);
  cv::Mat labels, stats, cents;
  const int n = cv::connectedComponentsWithStats(part, labels, stats, cents, 8, CV_32S);
  std::vector<std::pair<cv::Point2d, double>> out;
  for (int l = 1; l < n; ++l) {
    if (stats.at<int>(l, cv::CC_STAT_AREA) < 100) continue;
    cv::Mat mf, gx, gy;
    cv::Mat(labels == l).convertTo(mf, CV_32F, 1 / 255.0);
    cv::GaussianBlur(mf, mf, cv::Size(), 1.0);
    cv::Sobel(mf, gx, CV_32F, 1, 0, 3);
    cv::Sobel(mf, gy, CV_32F, 0, 1, 3);
    double sc = 0, ss = 0;
    for (int r = 0; r < mf.rows; ++r)
      for (int c = 0; c < mf.cols; ++c) {
        const double x = gx.at<float>(r, c), y = gy.at<float>(r, c), w = x * x + y * y;
        if (w == 0) continue;
        const double phi = std::atan2(y, x);
        sc += w * std::cos(4 * phi), ss += w * std::sin(4 * phi);
      }
    out.push_back({{(cents.at<double>(l, 0) + 0.5) / kFine - 0.5,
                    (cents.at<double>(l, 1) + 0.5) / kFine - 0.5},
                   0.25 * std::atan2(ss, sc) * 180 / CV_PI});
  }
  return out;
}

cv::Point2d chamber_to_px(double x_um, double y_um, const sim::Truth& t) {
  const double th = t.image_rotation_deg * CV_PI / 180, p = t.pixel_size_nm * 1e-3;
  const double a = x_um * std::cos(th) + y_um * std::sin(th);
  const double b = -x_um * std::sin(th) + y_um * std::cos(th);
  return {a / p + 0.5 * kSize - 0.5, b / p + 0.5 * kSize - 0.5};
}

}  // namespace

TEST_CASE("locator on the handling preset: the parts and the finger tips against its truth",
          "[unit][vision][sim]") {
  int truth_n = 0, found_n = 0, false_n = 0;
  double max_c = 0, sum_sq_c = 0, max_a = 0, sum_sq_a = 0, max_tip_centre = 0, max_axis = 0;
  for (const std::uint64_t seed : {1, 2, 3, 4, 5, 6}) {
    auto w = handling_world(seed, kSize);
    auto f = w->acquire();
    REQUIRE(f);
    const cv::Mat img = (*f)->image;
    const sim::Truth tr = w->truth();
    const sim::HandlingTruth ht = w->handling_truth();
    const double p = tr.pixel_size_nm * 1e-3;
    INFO("seed " << seed << ", SNR " << tr.snr_db << " dB, " << p << " um/px");
    const auto tips = vision::find_finger_tips(img);
    REQUIRE(tips);
    const cv::Point2d tc = chamber_to_px(ht.gripper_um[0], ht.gripper_um[1], tr);
    max_tip_centre = std::max(max_tip_centre, cv::norm(tips->centre_px - tc));
    max_axis = std::max(
        max_axis,
        std::abs(std::remainder(tips->axis_angle_deg - (-90.0 - tr.image_rotation_deg), 360.0)));
    CHECK(std::abs(tips->gap_px - ht.gap_um / p) <= 2.0);
    const auto found = vision::find_parts(img, 6.0 / p, tips->mask);
    auto fine = handling_world(seed, kSize * kFine);
    const auto truth = truth_parts(fine->true_height_map_um());
    for (const vision::PartPose& q : found) {  // nothing else is a part
      const bool a_part = std::any_of(truth.begin(), truth.end(), [&](const auto& t) {
        return cv::norm(t.first - q.centre_px) < 3.0 / p;
      });
      INFO("found a part at " << q.centre_px);
      CHECK(a_part);
      false_n += a_part ? 0 : 1;
    }
    for (const auto& [c, a] : truth) {
      ++truth_n;
      const auto it =
          std::min_element(found.begin(), found.end(), [&](const auto& x, const auto& y) {
            return cv::norm(x.centre_px - c) < cv::norm(y.centre_px - c);
          });
      INFO("part at " << c);
      REQUIRE(it != found.end());
      const double d = cv::norm(it->centre_px - c), da = angle_diff_deg(it->angle_deg, a);
      CHECK(d <= 0.75);
      if (d > 3) continue;
      ++found_n;
      max_c = std::max(max_c, d), sum_sq_c += d * d;
      max_a = std::max(max_a, std::abs(da)), sum_sq_a += da * da;
    }
  }
  const double rms_c = std::sqrt(sum_sq_c / std::max(found_n, 1)),
               rms_a = std::sqrt(sum_sq_a / std::max(found_n, 1));
  WARN("handling preset, 6 frames: parts found "
       << found_n << "/" << truth_n << ", false " << false_n << ", centre RMS " << rms_c << " max "
       << max_c << " px, angle RMS " << rms_a << " max " << max_a << " deg; tips' centre max "
       << max_tip_centre << " px, axis max " << max_axis << " deg");
  CHECK(truth_n >= 15);
  CHECK(found_n == truth_n);
  CHECK(rms_c <= 0.25);
  CHECK(rms_a <= 1.5);
  CHECK(max_tip_centre <= 1.0);
  CHECK(max_axis <= 1.0);
}
