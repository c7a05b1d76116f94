// The micro-handling model (sim::HandlingModel) against its own truth: grasp, carry, drop,
// release and sticking, touch-off and wipe, substrate and part contacts, collisions.
#include <algorithm>
#include <catch2/catch.hpp>
#include <cmath>
#include <string>

#include "semservo/sim/handling_model.hpp"

using semservo::sim::HandlingConfig;
using semservo::sim::HandlingInputs;
using semservo::sim::HandlingModel;
using semservo::sim::HandlingTruth;
using semservo::sim::PartState;

namespace {

/// Actuation voltage that commands gap g (um) with the 30 um jaws: g = 30 (1 - (V/150)^2).
double volts_for_gap(double g) { return 150 * std::sqrt(1 - g / 30.0); }

int count_events(const HandlingTruth& t, const std::string& kind) {
  return static_cast<int>(std::count_if(t.events.begin(), t.events.end(),
                                        [&](const auto& e) { return e.kind == kind; }));
}

/// One part, no stage rotation, the gripper 60 um above the substrate at (0, -20).
struct Rig {
  HandlingConfig cfg;
  HandlingInputs in;
  HandlingModel m;
  double px = 0, py = 0;  // the part's start, chamber = specimen frame here
  explicit Rig(HandlingConfig c = one_part(), double stage_rotation_deg = 0)
      : cfg(c), in(start()), m(cfg, 11, stage_rotation_deg, in) {
    const auto t = m.truth();
    px = t.parts[0].x_um, py = t.parts[0].y_um;
  }
  static HandlingConfig one_part() {
    HandlingConfig c;
    c.part_count = 1;
    return c;
  }
  static HandlingInputs start() {
    HandlingInputs s;
    s.gripper_um = {0, -20, 60};
    return s;
  }
  HandlingTruth step() {
    in.time_s += 0.1;
    m.update(in);
    return m.truth();
  }
  /// Open gripper over the part (part centre 3 um behind the tips), tips 1 um above the
  /// substrate: the 2.5 um part lies between the fingers.
  HandlingTruth approach() {
    in.gripper_um[0] = px, in.gripper_um[1] = py - 3;
    step();
    in.gripper_um[2] = 1.0;
    return step();
  }
  HandlingTruth close_to_gap(double g) {
    in.gripper_v = volts_for_gap(g);
    return step();
  }
};

}  // namespace

TEST_CASE("handling: parts are scattered in front of the open gripper's tips", "[unit][sim]") {
  HandlingConfig cfg;
  cfg.part_count = 5;
  HandlingInputs in;
  in.gripper_um = {0, -20, 60};
  HandlingModel m(cfg, 3, 0, in);
  const auto t = m.truth();
  REQUIRE(t.parts.size() == 5);
  CHECK(t.gap_um == Approx(30));
  for (std::size_t i = 0; i < t.parts.size(); ++i) {
    const auto& p = t.parts[i];
    CHECK(p.state == PartState::on_substrate);
    CHECK(p.z_um == 0);
    CHECK(std::abs(p.rotation_deg) <= cfg.part_max_rotation_deg);
    CHECK(p.y_um < -20 - 10);  // before the tips, not under the fingers
    for (std::size_t j = 0; j < i; ++j)
      CHECK(std::hypot(p.x_um - t.parts[j].x_um, p.y_um - t.parts[j].y_um) >= 3 * 6.0);
    // Part 0 is the nearest to the tips and 8 um or more behind every other part.
    if (i > 0) {
      CHECK(p.y_um <= t.parts[0].y_um - 8);
      CHECK(std::hypot(p.x_um, p.y_um + 20) > std::hypot(t.parts[0].x_um, t.parts[0].y_um + 20));
    }
  }
  HandlingModel again(cfg, 3, 0, in), other(cfg, 4, 0, in);
  CHECK(again.truth().parts[2].x_um == t.parts[2].x_um);
  CHECK(other.truth().parts[2].x_um != t.parts[2].x_um);
}

TEST_CASE("handling: a grasp above the hold force holds the part and carries it", "[unit][sim]") {
  Rig r;
  auto t = r.approach();
  CHECK(t.gripper_um[2] == Approx(1.0));  // nothing under the fingers stops them
  CHECK(t.finger_force_un[0] == 0);
  // Touching but under the hold force (2 uN): squeezed, squared, not held.
  t = r.close_to_gap(5.5);
  const double w = 6 * (std::cos(t.parts[0].rotation_deg * M_PI / 180) +
                        std::abs(std::sin(t.parts[0].rotation_deg * M_PI / 180)));
  CHECK(t.held_part == -1);
  CHECK(std::abs(t.parts[0].rotation_deg) < 0.2);      // squared by the jaws (stage rotation 0)
  CHECK(t.parts[0].x_um == Approx(r.px).margin(0.2));  // centred between the fingers
  CHECK(t.grip_force_un == Approx(2.0 * (w - 5.5)).margin(1e-9));
  CHECK(t.gap_um == Approx(w));
  CHECK(r.m.sensor_force_un() == Approx(t.grip_force_un));
  t = r.close_to_gap(4);
  CHECK(t.held_part == 0);
  CHECK(t.parts[0].state == PartState::held);
  CHECK(t.grip_force_un == Approx(2.0 * (w - 4)).margin(1e-9));
  CHECK(count_events(t, "grasp") == 1);
  // Lift 15 um and carry 20 um in x: the part goes along, its bottom 1 um under the tips.
  r.in.gripper_um[2] += 15;
  r.in.gripper_um[0] += 20;
  t = r.step();
  CHECK(t.parts[0].x_um == Approx(r.px + 20).margin(1e-9));
  CHECK(t.parts[0].y_um == Approx(r.py).margin(1e-9));
  CHECK(t.parts[0].z_um == Approx(15.0).margin(1e-9));
  CHECK(t.parts[0].state == PartState::held);
  // The stage moves the substrate under the held part: the part's substrate position changes.
  r.in.stage_um[0] = 10;
  t = r.step();
  CHECK(t.parts[0].x_um == Approx(r.px + 10).margin(1e-9));
}

TEST_CASE("handling: under the hold force the part stays on the substrate", "[unit][sim]") {
  Rig r;
  r.approach();
  r.close_to_gap(5.5);  // 1 uN or so: under 2 uN
  r.in.gripper_um[2] += 15;
  const auto t = r.step();
  CHECK(t.held_part == -1);
  CHECK(t.parts[0].z_um == 0);
  CHECK(t.grip_force_un == 0);  // the fingers left it
  CHECK(count_events(t, "grasp") == 0);
}

TEST_CASE("handling: a force falling while lifted drops the part where it is", "[unit][sim]") {
  Rig r;
  r.approach();
  r.close_to_gap(4);
  r.in.gripper_um[2] += 15;
  r.in.gripper_um[0] += 20;
  r.in.gripper_um[1] += 7;
  auto t = r.step();
  REQUIRE(t.held_part == 0);
  t = r.close_to_gap(5.8);  // force under the hold force
  CHECK(t.held_part == -1);
  CHECK(count_events(t, "drop") == 1);
  CHECK(count_events(t, "release") == 0);
  CHECK(t.parts[0].state == PartState::on_substrate);
  CHECK(t.parts[0].z_um == 0);
  CHECK(t.parts[0].x_um == Approx(r.px + 20).margin(1e-9));
  CHECK(t.parts[0].y_um == Approx(r.py + 7).margin(1e-9));
  // It stays on the substrate when the gripper moves on.
  r.in.gripper_um[0] += 30;
  t = r.step();
  CHECK(t.parts[0].x_um == Approx(r.px + 20).margin(1e-9));
}

TEST_CASE("handling: release on the substrate, with adhesion the part sticks to a finger",
          "[unit][sim]") {
  SECTION("no adhesion: released where it was set down") {
    Rig r;
    r.approach();
    r.close_to_gap(4);
    r.in.gripper_um[2] += 10;
    r.in.gripper_um[0] += 20;
    r.step();
    r.in.gripper_um[2] -= 10;  // set down exactly on the substrate
    r.step();
    auto t = r.close_to_gap(30);
    CHECK(count_events(t, "release") == 1);
    CHECK(count_events(t, "stick") == 0);
    r.in.gripper_um[2] += 20;
    t = r.step();
    CHECK(t.parts[0].state == PartState::on_substrate);
    CHECK(t.parts[0].x_um == Approx(r.px + 20).margin(1e-9));
    CHECK(t.parts[0].z_um == 0);
  }
  HandlingConfig cfg = Rig::one_part();
  cfg.adhesion_probability = 1;
  Rig r(cfg);
  r.approach();
  r.close_to_gap(4);
  r.in.gripper_um[0] += 20;
  r.step();
  auto t = r.close_to_gap(30);
  CHECK(count_events(t, "release") == 1);
  CHECK(count_events(t, "stick") == 1);
  CHECK(t.stuck_part == 0);
  CHECK(t.held_part == -1);
  // It goes up with the gripper, against one finger's inner face.
  r.in.gripper_um[2] += 10;
  t = r.step();
  CHECK(t.parts[0].state == PartState::stuck);
  CHECK(t.parts[0].z_um == Approx(10).margin(1e-9));
  CHECK(std::abs(t.parts[0].x_um - (r.px + 20)) == Approx(12).margin(0.05));  // 15 - 3 um
  SECTION("touch-off: pressed on the substrate harder than the adhesion force") {
    r.in.gripper_um[2] -= 10.05;  // 0.05 um into the substrate: 0.5 uN, not enough
    t = r.step();
    CHECK(t.parts[0].state == PartState::stuck);
    CHECK(count_events(t, "substrate_contact") == 1);
    r.in.gripper_um[2] -= 0.1;  // 1.5 uN > 1 uN
    t = r.step();
    CHECK(t.parts[0].state == PartState::on_substrate);
    CHECK(count_events(t, "detach") == 1);
    const double x = t.parts[0].x_um;
    r.in.gripper_um[2] += 20;
    t = r.step();
    CHECK(t.parts[0].z_um == 0);
    CHECK(t.parts[0].x_um == x);
  }
  SECTION("wipe: dragged 1 um along the substrate while touching it") {
    r.in.gripper_um[2] -= 10.05;  // touching with 0.5 uN
    r.step();
    r.in.gripper_um[1] += 0.6;
    t = r.step();
    CHECK(t.parts[0].state == PartState::stuck);
    r.in.gripper_um[1] += 0.6;
    t = r.step();
    CHECK(t.parts[0].state == PartState::on_substrate);
    CHECK(count_events(t, "detach") == 1);
  }
  SECTION("closing the jaws on a stuck part grasps it again, centred") {
    t = r.close_to_gap(4);
    CHECK(t.held_part == 0);
    CHECK(t.stuck_part == -1);
    CHECK(count_events(t, "grasp") == 2);
    CHECK(t.parts[0].x_um == Approx(r.px + 20).margin(1e-9));
    CHECK(t.parts[0].z_um == Approx(10).margin(1e-9));
  }
  SECTION("lifted and lowered without touching: still stuck") {
    r.in.gripper_um[2] -= 9.9;
    r.in.gripper_um[1] += 5;
    t = r.step();
    CHECK(t.parts[0].state == PartState::stuck);
    CHECK(t.parts[0].z_um == Approx(0.1).margin(1e-9));
  }
}

TEST_CASE("handling: the substrate stops the fingers and reports the contact force",
          "[unit][sim]") {
  Rig r;
  r.in.gripper_um[0] = 200;  // nothing under the fingers
  r.in.gripper_um[2] = 0.5;
  auto t = r.step();
  CHECK(t.gripper_um[2] == Approx(0.5));
  CHECK(r.m.sensor_force_un() == 0);
  r.in.gripper_um[2] = -1;  // 1 um below the surface: 10 uN, over both fingers
  t = r.step();
  CHECK(t.gripper_um[2] == 0);
  CHECK(r.m.tip_z_um() == 0);
  CHECK(t.finger_force_un[0] == Approx(5));
  CHECK(t.finger_force_un[1] == Approx(5));
  CHECK(r.m.sensor_force_un() == Approx(5));
  CHECK(count_events(t, "substrate_contact") == 1);
  CHECK_FALSE(t.collision);
  // The stage raises the substrate into the fingers: the same contact, harder.
  r.in.stage_um[2] = 1;
  t = r.step();
  CHECK(t.gripper_um[2] == Approx(1));
  CHECK(t.finger_force_un[0] == Approx(10));
  CHECK(count_events(t, "substrate_contact") == 1);
  r.in.gripper_um[2] = -4;  // 5 um: 25 uN a finger, over the 20 uN limit
  t = r.step();
  CHECK(t.collision);
  CHECK(count_events(t, "collision") == 1);
  CHECK(t.max_finger_force_un == Approx(25));
  // Lifted off: no force, the peak is remembered.
  r.in.gripper_um[2] = 5;
  t = r.step();
  CHECK(t.finger_force_un[0] == 0);
  CHECK(t.max_finger_force_un == Approx(25));
  CHECK(count_events(t, "collision") == 1);
}

TEST_CASE("handling: a finger lowered onto a part stops on its top", "[unit][sim]") {
  Rig r;
  // The left finger (x from -15 - 20.6 to -15 um near the tips) over the part.
  r.in.gripper_um[0] = r.px + 25, r.in.gripper_um[1] = r.py - 3;
  r.step();
  r.in.gripper_um[2] = 1.0;
  auto t = r.step();
  CHECK(t.gripper_um[2] == Approx(2.5));  // the part's top
  CHECK(t.finger_force_un[0] == Approx(15));
  CHECK(t.finger_force_un[1] == 0);
  REQUIRE(count_events(t, "substrate_contact") == 1);
  CHECK(t.events.back().part == 0);
  CHECK_FALSE(t.collision);
  r.in.gripper_um[2] = 0.0;
  t = r.step();
  CHECK(t.collision);
  CHECK(t.parts[0].state == PartState::on_substrate);
  CHECK(t.parts[0].x_um == Approx(r.px));  // not moved
}

TEST_CASE("handling: truth is in stage axes, the jaws square the part to the fingers' angle",
          "[unit][sim]") {
  Rig r(Rig::one_part(), 2.0);  // stage axes 2 deg from the scan axes
  const auto t0 = r.m.truth();
  // Stage +10 um along its x: the part (on the substrate) keeps its substrate position.
  r.in.stage_um[0] = 10;
  auto t = r.step();
  CHECK(t.parts[0].x_um == Approx(t0.parts[0].x_um).margin(1e-9));
  // The part's chamber position moved by R(2 deg) (10, 0).
  const double c = std::cos(2 * M_PI / 180), s = std::sin(2 * M_PI / 180);
  const double cx = c * t.parts[0].x_um - s * t.parts[0].y_um + 10 * c;
  const double cy = s * t.parts[0].x_um + c * t.parts[0].y_um + 10 * s;
  r.in.gripper_um[0] = cx, r.in.gripper_um[1] = cy - 3;
  r.step();
  r.in.gripper_um[2] = 1;
  r.step();
  t = r.close_to_gap(4);
  REQUIRE(t.held_part == 0);
  CHECK(t.parts[0].rotation_deg == Approx(-2.0).margin(0.2));  // fingers along chamber y
  // Carried 20 um along chamber x: R(-2 deg) (20, 0) in stage axes.
  const auto before = t.parts[0];
  r.in.gripper_um[2] += 10;
  r.in.gripper_um[0] += 20;
  t = r.step();
  CHECK(t.parts[0].x_um - before.x_um == Approx(20 * c).margin(1e-9));
  CHECK(t.parts[0].y_um - before.y_um == Approx(-20 * s).margin(1e-9));
}
