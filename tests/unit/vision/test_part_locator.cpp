// The part and finger locator (issue L) against synthetic SEM frames with exact truth: square
// parts rotated within +-10 deg at SNR 0-10 dB with defocus blur on a textured substrate, and
// the gripper's two (out of focus) fingers entering from any side. The task must place a part
// within 0.5 um and 1 deg, so centres are held to 0.5 px and angles to 1 deg (parts of 14 px:
// 0.43 um pixels).
#include <catch2/catch.hpp>

#include <cmath>
#include <cstdio>
#include <stdexcept>

#include "semservo/vision/part_locator.hpp"
#include "synthetic_handling.hpp"

using namespace semservo;
using semservo_test::SynthFingers;
using semservo_test::SynthPart;
using semservo_test::SynthScene;

namespace {

double angle_diff_deg(double a, double b) {
  double d = std::fmod(a - b, 90.0);
  if (d > 45) d -= 90;
  if (d <= -45) d += 90;
  return d;
}

struct Errors {
  int truth = 0, found = 0, false_pos = 0;
  double max_centre = 0, sum_sq_centre = 0, max_angle = 0, sum_sq_angle = 0;
  void add(double ce, double ae) {
    ++found;
    max_centre = std::max(max_centre, ce);
    sum_sq_centre += ce * ce;
    max_angle = std::max(max_angle, std::abs(ae));
    sum_sq_angle += ae * ae;
  }
  double rms_centre() const { return found ? std::sqrt(sum_sq_centre / found) : 0; }
  double rms_angle() const { return found ? std::sqrt(sum_sq_angle / found) : 0; }
};

/// Matches found parts to the truth (nearest within half a side) and accumulates the errors.
void score(const std::vector<vision::PartPose>& found, const std::vector<SynthPart>& truth,
           Errors& e) {
  e.truth += static_cast<int>(truth.size());
  std::vector<bool> used(found.size(), false);
  for (const SynthPart& t : truth) {
    int best = -1;
    double bd = 0.5 * t.side_px;
    for (std::size_t i = 0; i < found.size(); ++i) {
      const double d = cv::norm(found[i].centre_px - t.centre_px);
      if (!used[i] && d < bd) bd = d, best = static_cast<int>(i);
    }
    if (best < 0) continue;
    used[static_cast<std::size_t>(best)] = true;
    e.add(bd, angle_diff_deg(found[static_cast<std::size_t>(best)].angle_deg, t.angle_deg));
  }
  for (bool u : used) e.false_pos += u ? 0 : 1;
}

}  // namespace

// In focus (blur 0.7 px) the centre is held to 0.5 px and the angle to 1 deg RMS; defocused
// (blur 2 px: the rims melt into the substrate's texture) to 0.75 px (0.3 um at 0.42 um pixels,
// within the task's 0.5 um) and 2.5 deg RMS. A single frame's angle of a small part at 0 dB is
// the weak figure: the task averages frames or squares the part in the jaws.
TEST_CASE("find_parts: centre and angle against truth at SNR 0-10 dB, in focus and defocused",
          "[unit][vision]") {
  for (const double side : {14.0, 24.0})
    for (const double snr : {10.0, 5.0, 0.0})
      for (const double blur : {0.7, 2.0}) {
        Errors e;
        for (unsigned seed = 1; seed <= 4; ++seed) {
          SynthScene s;
          s.snr_db = snr;
          s.part_blur_sigma_px = blur;
          s.seed = seed * 7 + static_cast<unsigned>(side);
          s.parts = semservo_test::scatter_parts(4, side, 10, {60, 60, 392, 392}, s.seed);
          const cv::Mat img = semservo_test::render(s);
          score(vision::find_parts(img, side), s.parts, e);
        }
        WARN("side " << side << " px, SNR " << snr << " dB, blur " << blur << " px: found "
                     << e.found << "/" << e.truth << ", false " << e.false_pos << ", centre RMS "
                     << e.rms_centre() << " max " << e.max_centre << " px, angle RMS "
                     << e.rms_angle() << " max " << e.max_angle << " deg");
        const bool focused = blur < 1;
        CHECK(e.found == e.truth);
        CHECK(e.false_pos == 0);
        CHECK(e.max_centre <= (focused ? 0.5 : 0.75));
        CHECK(e.rms_angle() <= (focused ? 1.0 : 2.5));
        CHECK(e.max_angle <= 4.0);
      }
}

TEST_CASE("find_parts: parts beside the gripper's fingers, with and without the finger mask",
          "[unit][vision]") {
  SynthScene s;
  s.snr_db = 3;
  SynthFingers f;
  f.tip_px = {256, 230};
  f.gap_px = 70;
  f.width_px = 90;
  s.fingers = f;
  // One part between the open fingers' tips, two on the free substrate.
  s.parts = {{{256.3, 222.6}, 14, 6.5}, {{120.2, 90.7}, 14, -8.0}, {{400.6, 110.1}, 14, 3.0}};
  const cv::Mat img = semservo_test::render(s);
  Errors e;
  score(vision::find_parts(img, 14), s.parts, e);
  INFO("no mask: found " << e.found << ", false " << e.false_pos << ", centre max " << e.max_centre
                         << " px, angle max " << e.max_angle << " deg");
  CHECK(e.found == 3);
  CHECK(e.max_centre <= 0.5);
  // The blurred fingers' corners can pass for parts: the fingers' mask keeps them out.
  const auto tips = vision::find_finger_tips(img);
  REQUIRE(tips);
  REQUIRE(tips->mask.size() == img.size());
  CHECK(tips->mask.at<uchar>(400, 170) == 255);  // on the left finger
  CHECK(tips->mask.at<uchar>(222, 256) == 0);    // between the tips
  Errors em;
  score(vision::find_parts(img, 14, tips->mask), s.parts, em);
  INFO("fingers masked: found " << em.found << ", false " << em.false_pos);
  CHECK(em.found == 3);
  CHECK(em.false_pos == 0);
}

TEST_CASE("find_parts: pure noise and a flat image hold no part", "[unit][vision]") {
  for (unsigned seed = 1; seed <= 5; ++seed) {
    SynthScene s;
    s.seed = seed;
    s.snr_db = 0;  // noise as strong as the substrate's texture
    const cv::Mat img = semservo_test::render(s);
    INFO("seed " << seed);
    CHECK(vision::find_parts(img, 14).empty());
    cv::Mat noise(512, 512, CV_8U);
    cv::randn(noise, 128, 30);
    CHECK(vision::find_parts(noise, 14).empty());
  }
  CHECK(vision::find_parts(cv::Mat(256, 256, CV_8U, cv::Scalar(90)), 14).empty());
}

TEST_CASE("find_parts, teach_part, match_part: preconditions", "[unit][vision]") {
  CHECK_THROWS_AS(vision::find_parts(cv::Mat(), 14), std::invalid_argument);
  CHECK_THROWS_AS(vision::find_parts(cv::Mat(64, 64, CV_8UC3), 14), std::invalid_argument);
  CHECK_THROWS_AS(vision::find_parts(cv::Mat(64, 64, CV_8U), 0), std::invalid_argument);
  CHECK_THROWS_AS(vision::find_parts(cv::Mat(64, 64, CV_8U), 14, cv::Mat(32, 32, CV_8U)),
                  std::invalid_argument);
  vision::PartPose p;
  p.centre_px = {32, 32};
  CHECK_THROWS_AS(vision::teach_part(cv::Mat(64, 64, CV_8U), p), std::invalid_argument);
  CHECK_THROWS_AS(vision::match_part(cv::Mat(64, 64, CV_8U), vision::PartTemplate{}),
                  std::invalid_argument);
  CHECK_THROWS_AS(vision::find_finger_tips(cv::Mat()), std::invalid_argument);
}

TEST_CASE("teach_part and match_part: a taught part found again, moved and turned",
          "[unit][vision]") {
  Errors e;
  double min_score = 1;
  for (const double snr : {10.0, 5.0, 0.0})
    for (unsigned seed = 1; seed <= 4; ++seed) {
      SynthScene s;
      s.snr_db = snr;
      s.seed = seed;
      s.part_blur_sigma_px = 1.2;
      s.parts = {{{200.4, 240.7}, 14, 2.0 + seed}};
      const cv::Mat taught_frame = semservo_test::render(s);
      const auto found = vision::find_parts(taught_frame, 14);
      REQUIRE_FALSE(found.empty());
      const vision::PartTemplate t = vision::teach_part(taught_frame, found.front());
      CHECK(t.image.type() == CV_32FC1);
      CHECK(std::abs(cv::mean(t.image)[0]) < 1e-3);
      // The part carried 60 px and turned by up to +-10 deg, in a fresh noisy frame.
      const double turn = (seed % 2 ? 1 : -1) * 2.5 * seed;
      SynthScene s2 = s;
      s2.seed = seed + 100;
      s2.parts = {{{260.0 + 0.37 * seed, 251.3 - 0.21 * seed}, 14, 2.0 + seed + turn}};
      const cv::Mat frame = semservo_test::render(s2);
      const auto m = vision::match_part(frame, t, {180, 170, 160, 160}, 15, 0.3);
      INFO("SNR " << snr << " seed " << seed);
      REQUIRE(m);
      min_score = std::min(min_score, m->score);
      e.truth += 1;
      e.add(cv::norm(m->centre_px - s2.parts[0].centre_px),
            angle_diff_deg(m->angle_deg, s2.parts[0].angle_deg));
    }
  WARN("match_part over " << e.found << " frames (SNR 0-10 dB): centre RMS " << e.rms_centre()
                          << " max " << e.max_centre << " px, angle RMS " << e.rms_angle()
                          << " max " << e.max_angle << " deg, lowest score " << min_score);
  CHECK(e.max_centre <= 0.5);
  CHECK(e.rms_angle() <= 1.5);
  CHECK(e.max_angle <= 2.5);
  CHECK(min_score >= 0.5);  // the interface's default floor keeps every true match
}

TEST_CASE("match_part: no part in the search region is nullopt", "[unit][vision]") {
  SynthScene s;
  s.snr_db = 5;
  s.parts = {{{200.4, 240.7}, 14, 4}};
  const cv::Mat img = semservo_test::render(s);
  const auto found = vision::find_parts(img, 14);
  REQUIRE(found.size() == 1);
  const vision::PartTemplate t = vision::teach_part(img, found.front());
  // The part itself matches well; the empty substrate elsewhere does not.
  const auto self = vision::match_part(img, t);
  REQUIRE(self);
  CHECK(self->score > 0.8);
  CHECK(!vision::match_part(img, t, {300, 300, 150, 150}));
  cv::Mat noise(512, 512, CV_8U);
  cv::randn(noise, 128, 30);
  CHECK(!vision::match_part(noise, t));
}

// Fingers 80 px wide, 46-55 px apart, out of focus (blur 2 and 5 px) over a textured
// substrate, a part between the tips. The centre between the tips (where the task aligns the
// part) within 1 px RMS and 2 px, the corners 2.5 px, the gap 3 px (blurred edges over the
// substrate's texture scatter), the axis 1 deg (the long inner edges hold it).
TEST_CASE("find_finger_tips: tips, gap and axis against truth, fingers from any side",
          "[unit][vision]") {
  double max_centre = 0, sum_sq_centre = 0, max_tip = 0, max_gap = 0, max_axis = 0;
  int n = 0;
  for (const double axis : {-90.0, -84.0, 0.0, 93.0, 180.0})
    for (const double snr : {10.0, 0.0})
      for (const double blur : {2.0, 5.0}) {
        SynthScene s;
        s.snr_db = snr;
        s.seed = static_cast<unsigned>(axis + 400 + blur);
        SynthFingers f;
        const double a = axis * CV_PI / 180;
        f.tip_px = cv::Point2d(255.3, 250.8) + 40 * cv::Point2d(std::cos(a), std::sin(a));
        f.axis_deg = axis;
        f.gap_px = 40 + blur * 3;
        f.width_px = 80;
        f.blur_sigma_px = blur;
        s.fingers = f;
        s.parts = {{f.tip_px + cv::Point2d(0.3, -0.2), 14, 5}, {{100, 120}, 14, -3}};
        const cv::Mat img = semservo_test::render(s);
        const auto t = vision::find_finger_tips(img);
        INFO("axis " << axis << " SNR " << snr << " blur " << blur);
        REQUIRE(t);
        const double ec = cv::norm(t->centre_px - f.tip_px);
        const double et = std::max(cv::norm(t->left_tip_px - f.left_tip()),
                                   cv::norm(t->right_tip_px - f.right_tip()));
        const double ea = std::abs(std::remainder(t->axis_angle_deg - axis, 360.0));
        const double eg = std::abs(t->gap_px - f.gap_px);
        INFO("centre " << t->centre_px << " truth " << f.tip_px << ", left " << t->left_tip_px
                       << " truth " << f.left_tip() << ", gap " << t->gap_px << ", axis "
                       << t->axis_angle_deg);
        CHECK(ec <= 2.0);  // 0.85 um at 0.42 um pixels: the open jaws clear a 6 um part by 12 um
        CHECK(et <= 2.5);
        CHECK(eg <= 3.0);
        CHECK(ea <= 1.0);
        CHECK(t->left_box.area() > 0);
        CHECK(t->right_box.area() > 0);
        max_centre = std::max(max_centre, ec), sum_sq_centre += ec * ec;
        max_tip = std::max(max_tip, et);
        max_gap = std::max(max_gap, eg), max_axis = std::max(max_axis, ea);
        ++n;
      }
  const double rms_centre = std::sqrt(sum_sq_centre / n);
  WARN("find_finger_tips over " << n << " synthetic frames: centre RMS " << rms_centre << " max "
                                << max_centre << " px, tip corner max " << max_tip
                                << " px, gap max " << max_gap << " px, axis max " << max_axis
                                << " deg");
  CHECK(rms_centre <= 1.0);
}

TEST_CASE("find_finger_tips: fingers closed on a part, and closed on nothing", "[unit][vision]") {
  SynthScene s;
  s.snr_db = 5;
  SynthFingers f;
  f.tip_px = {255.3, 210.8};
  f.width_px = 80;
  f.blur_sigma_px = 2;
  SECTION("holding a 14 px part: the part joins the fingers in the segmentation, at the tips") {
    f.gap_px = 14;
    s.fingers = f;
    s.parts = {{f.tip_px + cv::Point2d(0, 4), 14, 0}};
    const auto t = vision::find_finger_tips(semservo_test::render(s));
    REQUIRE(t);
    CHECK(cv::norm(t->centre_px - f.tip_px) <= 1.0);
    CHECK(std::abs(t->gap_px - 14) <= 1.0);
    CHECK(std::abs(t->axis_angle_deg + 90) <= 1.0);
  }
  SECTION("closed: one region, not two fingers") {
    f.gap_px = 0;
    s.fingers = f;
    CHECK(!vision::find_finger_tips(semservo_test::render(s)));
  }
}

TEST_CASE("find_finger_tips: nullopt without two fingers in view", "[unit][vision]") {
  SynthScene s;
  s.snr_db = 5;
  s.parts = {{{200, 200}, 14, 3}, {{300, 320}, 14, -5}};
  SECTION("no fingers") { CHECK(!vision::find_finger_tips(semservo_test::render(s))); }
  SECTION("one finger only") {
    for (const bool left : {true, false}) {
      SynthFingers f;
      f.tip_px = {256, 250};
      f.width_px = 80;
      f.left = left, f.right = !left;
      s.fingers = f;
      CHECK(!vision::find_finger_tips(semservo_test::render(s)));
    }
  }
  SECTION("pure noise") {
    for (int seed = 1; seed <= 3; ++seed) {
      cv::setRNGSeed(seed);
      cv::Mat noise(512, 512, CV_8U);
      cv::randn(noise, 128, 30);
      CHECK(!vision::find_finger_tips(noise));
    }
  }
  SECTION("tips out of view") {
    SynthFingers f;
    f.tip_px = {256, -40};  // pointing up, ending above the frame
    f.width_px = 80;
    s.fingers = f;
    CHECK(!vision::find_finger_tips(semservo_test::render(s)));
  }
}
