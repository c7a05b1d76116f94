// The "handling" preset of the World: the manipulator, the gripper voltage and the stage drive
// the handling model; the force sensor, truth and the rendered frames follow it.
#include <algorithm>
#include <catch2/catch.hpp>
#include <cmath>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <string>

#include "semservo/sim/world.hpp"

namespace sim = semservo::sim;

namespace {

sim::WorldConfig handling_config(std::uint64_t seed = 5) {
  sim::WorldConfig c;
  c.specimen = "handling";
  c.drift = "none";
  c.seed = seed;
  return c;
}

double volts_for_gap(double g) { return 150 * std::sqrt(1 - g / 30.0); }

/// Chamber position (x, y) of part `id` on the substrate: R(stage rotation) (part + stage).
std::array<double, 2> part_chamber_um(const sim::World& w, int id) {
  const auto h = w.handling_truth();
  const auto s = w.true_stage_um();
  const double phi = w.config().stage_rotation_deg * M_PI / 180;
  const double x = h.parts[static_cast<std::size_t>(id)].x_um + s[0],
               y = h.parts[static_cast<std::size_t>(id)].y_um + s[1];
  return {std::cos(phi) * x - std::sin(phi) * y, std::sin(phi) * x + std::cos(phi) * y};
}

/// Manipulator steps that move the tips by (dx, dy) um and lower them by dz um: up first,
/// down last, so that low fingers never sweep the substrate.
void move_gripper_um(sim::World& w, double dx, double dy, double dz) {
  if (dz < 0) w.move_manipulator_steps(2, std::lround(dz / 0.02));
  w.move_manipulator_steps(0, std::lround(dx / 0.05));
  w.move_manipulator_steps(1, std::lround(dy / 0.05));
  if (dz > 0) w.move_manipulator_steps(2, std::lround(dz / 0.02));
}

/// Puts the open gripper over part 0 (its centre 3 um behind the tips), tips 1 um above the
/// substrate.
void approach_part(sim::World& w, int id = 0) {
  const auto p = part_chamber_um(w, id);
  const auto g = w.handling_truth().gripper_um;
  move_gripper_um(w, p[0] - g[0], p[1] - 3 - g[1], 0);
  move_gripper_um(w, 0, 0, g[2] - 1.0);
}

int count_events(const sim::HandlingTruth& t, const std::string& kind) {
  return static_cast<int>(std::count_if(t.events.begin(), t.events.end(),
                                        [&](const auto& e) { return e.kind == kind; }));
}

cv::Mat frame_f(sim::World& w) {
  auto f = w.acquire();
  REQUIRE(f);
  cv::Mat m;
  (*f)->image.convertTo(m, CV_64F);
  return m;
}

/// Centroid (px) of the positive part of d, over the pixels above half its maximum.
cv::Point2d positive_centroid(const cv::Mat& d) {
  double mx;
  cv::minMaxLoc(d, nullptr, &mx);
  double sx = 0, sy = 0, sw = 0;
  for (int r = 0; r < d.rows; ++r)
    for (int c = 0; c < d.cols; ++c) {
      const double v = d.at<double>(r, c);
      if (v < 0.5 * mx) continue;
      sx += v * c, sy += v * r, sw += v;
    }
  return {sx / sw, sy / sw};
}

}  // namespace

TEST_CASE("handling world: the preset's defaults and its [handling] table", "[unit][sim]") {
  sim::World w(handling_config());
  const auto t = w.truth();
  CHECK(*w.get_param("magnification") == 500);
  CHECK(t.pixel_size_nm == Approx(212.3 / 500 * 1e3));
  const auto h = w.handling_truth();
  REQUIRE(h.parts.size() == 3);
  CHECK(h.gripper_um[2] == Approx(60));
  CHECK(t.gripper_um[2] == Approx(60));
  CHECK(h.gap_um == Approx(30));
  CHECK(w.gripper_force_sensor_v() == Approx(0).margin(0.02 * 0.3));  // noise only
  // Every part is in the field, before the tips.
  for (int i = 0; i < 3; ++i) {
    const auto p = part_chamber_um(w, i);
    CHECK(std::abs(p[0]) < 100);
    CHECK(std::abs(p[1]) < 100);
    CHECK(p[1] < h.gripper_um[1]);
  }
  const auto j = nlohmann::json::parse(w.truth_json());
  REQUIRE(j.contains("handling"));
  CHECK(j["handling"]["parts"].size() == 3);
  CHECK(j["handling"]["parts"][0]["state"] == "on_substrate");
  // Other presets have no handling truth.
  CHECK(sim::World(sim::WorldConfig{}).handling_truth().parts.empty());

  auto cfg = sim::WorldConfig::from_toml_string(R"(
specimen = "handling"
[handling]
part_count = 2
adhesion_probability = 1
hold_force_un = 3
)");
  REQUIRE(cfg);
  CHECK(cfg->handling.part_count == 2);
  CHECK(cfg->handling.adhesion_probability == 1);
  CHECK(cfg->handling.hold_force_un == 3);
  CHECK(sim::World(*cfg).handling_truth().parts.size() == 2);
  auto bad = sim::WorldConfig::from_toml_string("[handling]\nadhesion_probability = 2\n");
  REQUIRE_FALSE(bad);
  CHECK(bad.error().message().find("handling.adhesion_probability") != std::string::npos);
  auto unknown = sim::WorldConfig::from_toml_string("[handling]\ngrip = 2\n");
  REQUIRE_FALSE(unknown);
  CHECK(unknown.error().message().find("grip") != std::string::npos);
}

TEST_CASE("handling world: grasp, force sensor, lift and carry through the device API",
          "[unit][sim]") {
  sim::World w(handling_config());
  approach_part(w);
  auto h = w.handling_truth();
  CHECK(h.gripper_um[2] == Approx(1.0).margin(0.011));
  w.set_gripper_voltage_v(volts_for_gap(4));
  h = w.handling_truth();
  REQUIRE(h.held_part == 0);
  CHECK(h.grip_force_un == Approx(4).margin(0.1));
  // 20 mV/uN with 0.05 uN noise.
  double mean = 0;
  for (int i = 0; i < 100; ++i) mean += w.gripper_force_sensor_v() / 0.02 / 100;
  CHECK(mean == Approx(h.grip_force_un).margin(0.03));
  const auto p0 = part_chamber_um(w, 0);
  move_gripper_um(w, 20, 0, -15);  // up 15 um, 20 um along x
  h = w.handling_truth();
  const auto p1 = part_chamber_um(w, 0);
  CHECK(p1[0] - p0[0] == Approx(20).margin(0.03));
  CHECK(p1[1] - p0[1] == Approx(0).margin(0.03));
  CHECK(h.parts[0].z_um == Approx(15).margin(0.03));
  CHECK(w.truth().gripper_opening_um == Approx(h.gap_um));
  // The true height map has the carried part's top (15 + 2.5 um) at its pixel and the left
  // finger's underside (16 um) where it lay, 20 um to the left.
  const cv::Mat hm = w.true_height_map_um();
  const double px_um = w.truth().pixel_size_nm * 1e-3;
  auto at = [&](const std::array<double, 2>& p) {
    return hm.at<float>(static_cast<int>(std::lround(p[1] / px_um + 255.5)),
                        static_cast<int>(std::lround(p[0] / px_um + 255.5)));
  };
  CHECK(at(p1) == Approx(17.5).margin(1e-4));
  CHECK(at(p0) == Approx(16).margin(1e-4));
  // Opening drops it where it is.
  w.set_gripper_voltage_v(volts_for_gap(5.8));
  h = w.handling_truth();
  CHECK(count_events(h, "drop") == 1);
  CHECK(h.parts[0].z_um == 0);
  CHECK(part_chamber_um(w, 0)[0] == Approx(p1[0]).margin(1e-6));
}

TEST_CASE("handling world: the substrate stops the tip, the sensor reads the contact",
          "[unit][sim]") {
  sim::World w(handling_config());
  move_gripper_um(w, 0, 60, 0);  // away from the parts (they lie before the tips)
  move_gripper_um(w, 0, 0, 62);  // 2 um past the surface: 20 uN over two fingers
  const auto h = w.handling_truth();
  CHECK(h.gripper_um[2] == Approx(0).margin(1e-9));
  CHECK(w.truth().gripper_um[2] == Approx(0).margin(1e-9));
  CHECK(h.finger_force_un[0] == Approx(10).margin(0.01));
  CHECK(w.gripper_force_sensor_v() == Approx(0.2).margin(0.02 * 0.3));
  CHECK(count_events(h, "substrate_contact") == 1);
  CHECK_FALSE(h.collision);
  move_gripper_um(w, 0, 0, 3);  // 5 um: 25 uN a finger
  CHECK(w.handling_truth().collision);
  CHECK(count_events(w.handling_truth(), "collision") == 1);
  // The true height map has the fingers at the substrate.
  const cv::Mat hm = w.true_height_map_um();
  double mx;
  cv::minMaxLoc(hm, nullptr, &mx);
  CHECK(mx < 3);
}

TEST_CASE("handling world: frames show a held part carried with the gripper", "[unit][sim]") {
  // Two worlds, the same seed and commands, but in one the jaws hold the part and in the other
  // they only touch it: their difference after the move is the part, gone from its old place
  // (negative) and carried to the new one (positive).
  auto cfg = handling_config(9);
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  sim::World held(cfg), left(cfg);
  for (sim::World* w : {&held, &left}) approach_part(*w);
  held.set_gripper_voltage_v(volts_for_gap(4));
  left.set_gripper_voltage_v(volts_for_gap(5.5));
  REQUIRE(held.handling_truth().held_part == 0);
  REQUIRE(left.handling_truth().held_part == -1);
  const auto p0 = part_chamber_um(held, 0);
  // Up 10 um, then 20 um right and 12 um down the image: the part's old place is then in front
  // of the tips, in view.
  for (sim::World* w : {&held, &left}) move_gripper_um(*w, 20, 12, -10);
  const auto p1 = part_chamber_um(held, 0);
  REQUIRE(part_chamber_um(left, 0)[0] == Approx(p0[0]).margin(1e-6));
  // The same finger gap in both (the held part holds it open).
  left.set_gripper_voltage_v(volts_for_gap(held.handling_truth().gap_um));
  REQUIRE(left.handling_truth().gap_um == Approx(held.handling_truth().gap_um).margin(1e-9));
  const cv::Mat a = frame_f(held), b = frame_f(left);
  const double px_um = held.truth().pixel_size_nm * 1e-3;
  auto to_px = [&](const std::array<double, 2>& p) {
    return cv::Point2d(p[0] / px_um + a.cols / 2.0 - 0.5, p[1] / px_um + a.rows / 2.0 - 0.5);
  };
  const cv::Mat d = a - b;
  const cv::Point2d arrived = positive_centroid(d), gone = positive_centroid(-d);
  CHECK(cv::norm(arrived - to_px(p1)) < 1.5);
  CHECK(cv::norm(gone - to_px(p0)) < 1.5);
  CHECK(cv::norm((arrived - gone) - cv::Point2d(20 / px_um, 12 / px_um)) < 1.5);
  // The part is brighter than the substrate it hides: the difference is large.
  double mx;
  cv::minMaxLoc(d, nullptr, &mx);
  CHECK(mx > 20);
}

TEST_CASE("handling world: a lifted part is blurred for its height, sharp when focused there",
          "[unit][sim]") {
  auto cfg = handling_config(9);
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  sim::World w(cfg);
  approach_part(w);
  w.set_gripper_voltage_v(volts_for_gap(4));
  REQUIRE(w.handling_truth().held_part == 0);
  move_gripper_um(w, 0, 0, -1500);  // 1.5 mm up: a 7.5 um defocus disc at 2.5 mrad
  const auto h = w.handling_truth();
  REQUIRE(h.parts[0].z_um == Approx(1500).margin(0.05));
  const double px_um = w.truth().pixel_size_nm * 1e-3;
  const auto p = part_chamber_um(w, 0);
  const int c0 = static_cast<int>(std::lround(p[0] / px_um + 255.5));
  const int r0 = static_cast<int>(std::lround(p[1] / px_um + 255.5));
  // Gradient energy over the part's outline (clear of the fingers' inner faces, 7 px either
  // side): its rims when sharp, a smooth blob when blurred.
  auto part_contrast = [&](const cv::Mat& f) {
    const cv::Mat roi = f(cv::Rect(c0 - 5, r0 - 10, 11, 21));
    double e = 0;
    for (int r = 1; r < roi.rows; ++r)
      for (int c = 1; c < roi.cols; ++c) {
        const double dx = roi.at<double>(r, c) - roi.at<double>(r, c - 1);
        const double dy = roi.at<double>(r, c) - roi.at<double>(r - 1, c);
        e += dx * dx + dy * dy;
      }
    return e;
  };
  const double on_substrate = part_contrast(frame_f(w));  // focused on the substrate
  const double part_top_um = 1500 + 2.5;
  REQUIRE_FALSE(w.set_param("wd_mm", cfg.specimen_wd_mm - part_top_um * 1e-3));
  const double on_part = part_contrast(frame_f(w));
  CHECK(on_part > 3 * on_substrate);
}
