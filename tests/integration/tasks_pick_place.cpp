// pick-and-place against the simulator's truth (pick_place_rig.hpp): over ten seeds, without
// drift, under the World's default drift and under strong drift, the part ends within 0.5 um
// and 1 deg of its target in at least nine, every other run fails naming its
// phase and reason (never a success the truth contradicts), the finger force never passes
// max_force_un, a part that sticks to a finger is detected and freed, and a part dropped on the
// way is reported.
#include <regex>

#include "pick_place_rig.hpp"

using namespace semservo;
using namespace semservo::pick_test;

namespace {

const std::regex kPhaseReason("^(locate|align|approach|grasp|carry|release|verify): .+");

/// What every run must show, success or not.
void check_common(const Outcome& o) {
  INFO("reason: " << o.reason());
  CHECK(o.after.max_finger_force_un <= 8.0);
  CHECK_FALSE(o.after.collision);
  CHECK(o.sim_s < 600);
  if (o.succeeded()) {
    CHECK(o.placement_error_um <= 0.5);
    CHECK(o.angle_error_deg <= 1.0);
  } else {
    CHECK(o.result.state() == pb::TASK_STATE_FAILED);
    CHECK(std::regex_search(o.reason(), kPhaseReason));
  }
}

void print(std::uint64_t seed, const Outcome& o) {
  if (o.part >= 0 && std::getenv("SEMSERVO_PICK_VERBOSE")) {
    const auto& b = o.before.parts.at(o.part);
    const auto& a = o.after.parts.at(o.part);
    std::ifstream pj(o.run_dir / "placement.json");
    std::string measured = "-";
    if (pj) {
      const auto j = nlohmann::json::parse(pj);
      measured =
          fmt::format("{:.3f} {:.3f}", j.at("dx_um").get<double>(), j.at("dy_um").get<double>());
    }
    fmt::print("  truth dx dy {:.3f} {:.3f}, measured {}\n", a.x_um - b.x_um, a.y_um - b.y_um,
               measured);
    for (const auto& e : o.after.events)
      fmt::print("  event {:.2f} s {} part {} {:.2f} uN\n", e.time_s, e.kind, e.part, e.force_un);
    if (!o.held.parts.empty()) {
      const auto& h = o.held.parts.at(o.part);
      fmt::print("  truth at the carry's start: {:.3f} {:.3f}\n", h.x_um - b.x_um, h.y_um - b.y_um);
    }
  }
  fmt::print(
      "pick-and-place seed {:2}: {} placement {:.3f} um, angle {:.3f} deg, max force "
      "{:.2f} uN, sim {:.1f} s, wall {:.1f} s{}{}\n",
      seed, o.succeeded() ? "ok    " : "FAILED", o.placement_error_um, o.angle_error_deg,
      o.after.max_finger_force_un, o.sim_s, o.wall_s, o.succeeded() ? "" : ": ",
      o.succeeded() ? "" : o.reason());
}

/// Ten seeds under one drift preset: at least nine placed within 0.5 um and 1 deg by truth, every
/// run honest (check_common), every success with its record.
void ten_seeds(const char* drift) {
  int placed = 0;
  for (std::uint64_t seed = 1; seed <= 10; ++seed) {
    PickPlaceRig rig({.seed = seed, .drift = drift});
    const Outcome o = rig.run();
    print(seed, o);
    check_common(o);
    if (o.succeeded()) {
      ++placed;
      // The record of the run: one image per phase, the force trace, the measured placement
      // (which agrees with the truth within the tolerance).
      for (const char* f : {"phases/1_locate.png", "phases/2_align.png", "phases/3_approach.png",
                            "phases/4_grasp.png", "phases/5_carry.png", "phases/6_release.png",
                            "phases/7_verify.png", "force.csv", "placement.json"})
        CHECK(fs::exists(o.run_dir / f));
      std::ifstream pj(o.run_dir / "placement.json");
      const auto j = nlohmann::json::parse(pj);
      CHECK(std::abs(j.at("error_um").get<double>() - o.placement_error_um) < 0.5);
    }
  }
  fmt::print("pick-and-place, drift {}: {}/10 placed within 0.5 um and 1 deg by truth\n", drift,
             placed);
  CHECK(placed >= 9);
}

}  // namespace

TEST_CASE("pick-and-place: ten seeds place the part within 0.5 um and 1 deg by truth",
          "[integration][slow][pick-and-place]") {
  ten_seeds("none");
}

// The World's default drift (the thesis' table 3.8) and four times it: the substrate and the
// gripper drift apart in the image while the held part's position is an estimate.
TEST_CASE("pick-and-place: ten seeds under the thesis' drift place the part within 0.5 um",
          "[integration][slow][pick-and-place]") {
  ten_seeds("thesis");
}

TEST_CASE("pick-and-place: ten seeds under strong drift place the part within 0.5 um",
          "[integration][slow][pick-and-place]") {
  ten_seeds("strong");
}

TEST_CASE("pick-and-place: a part that sticks to a finger is detected and released",
          "[integration][pick-and-place]") {
  PickPlaceRig rig({.seed = 3, .handling_toml = "adhesion_probability = 1.0"});
  bool reported = false;
  const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
    if (p.message().find("sticking") != std::string::npos) reported = true;
  });
  print(3, o);
  check_common(o);
  auto has = [&](const char* kind) {
    return std::any_of(o.after.events.begin(), o.after.events.end(),
                       [&](const sim::ContactEvent& e) { return e.kind == kind; });
  };
  REQUIRE(has("stick"));
  CHECK(reported);
  CHECK(has("detach"));
  REQUIRE(o.part >= 0);
  CHECK(o.after.parts.at(o.part).state == sim::PartState::on_substrate);
  CHECK(o.after.stuck_part == -1);
}

TEST_CASE("pick-and-place: a part dropped in transport is reported",
          "[integration][pick-and-place]") {
  PickPlaceRig rig({.seed = 2});
  int carry = 0;
  const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
    // Mid-carry the jaws lose their grip: the actuation sags to an opening 1.5 um wider than
    // the part is, the part falls.
    if (p.message().rfind("carry:", 0) == 0 && ++carry == 3) {
      const double opening_um = 6 + 1.5;
      rig.world->set_gripper_voltage_v(150 * std::sqrt(1 - opening_um / 30));
    }
  });
  print(2, o);
  INFO(o.reason());
  REQUIRE(carry >= 3);
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  CHECK(o.reason().rfind("carry: part lost", 0) == 0);
  CHECK(std::any_of(o.after.events.begin(), o.after.events.end(),
                    [](const sim::ContactEvent& e) { return e.kind == "drop"; }));
  CHECK(o.after.max_finger_force_un <= 8.0);
}
