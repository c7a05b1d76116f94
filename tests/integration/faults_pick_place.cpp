// Fault injection into pick-and-place (pick_place_rig.hpp): a frozen image stream, a
// manipulator that falls silent, a gripper whose jaws do not close, and a cancel. Each time the
// run stops its motion (no command after the fault shows), fails with the phase and a clear
// reason (or ends cancelled), and the finger force stays under its limit.
#include <regex>
#include <thread>

#include "pick_place_rig.hpp"

using namespace semservo;
using namespace semservo::pick_test;

namespace {

/// Where every actuator stands, by truth.
struct Pose {
  std::array<double, 3> gripper{};
  std::array<double, 3> stage_v{};
  double gap_um = 0;
  bool operator==(const Pose&) const = default;
};

Pose pose_of(sim::World& w) {
  Pose p;
  const auto h = w.handling_truth();
  p.gripper = h.gripper_um;
  p.gap_um = h.gap_um;
  for (int a = 0; a < 3; ++a) p.stage_v[a] = w.stage_voltage_v(a);
  return p;
}

}  // namespace

TEST_CASE("pick-and-place: a frozen image stream stops motion and fails the phase",
          "[integration][faults][pick-and-place]") {
  // From frame 60 on every frame repeats frame 59: the stream freezes in mid-run.
  PickPlaceRig rig(
      {.seed = 4, .faults_toml = "[[faults.freeze]]\nfrom_frame = 60\ncount = 1000000"});
  std::optional<Pose> at_freeze;
  rig.frames->on_first_repeat = [&] { at_freeze = pose_of(*rig.world); };
  const Outcome o = rig.run();
  INFO(o.reason());
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  // Repeats handed out end the wait as a frozen stream; repeats that a settings change in flight
  // filters out end it at the frame timeout. Either way the reason says the frames stopped.
  CHECK((o.reason().find("frozen image stream") != std::string::npos ||
         o.reason().find("no new frame") != std::string::npos));
  CHECK(std::regex_search(o.reason(), std::regex("^(locate|align|approach|grasp|carry): ")));
  // Nothing moved once the stream froze (the task waited for a fresh frame that never came).
  REQUIRE(at_freeze.has_value());
  CHECK(pose_of(*rig.world) == *at_freeze);
  CHECK(o.after.max_finger_force_un <= 8.0);
}

TEST_CASE("pick-and-place: a silent manipulator stops the run with its reason",
          "[integration][faults][pick-and-place]") {
  PickPlaceRig rig({.seed = 5});
  std::size_t requests_at_silence = 0;
  bool silenced = false;
  const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
    if (!silenced && p.message().rfind("approach: ", 0) == 0 &&
        p.message() != "approach: started") {
      silenced = true;
      requests_at_silence = rig.mm3a->requests().size();
      rig.mm3a->set_silent(true);
    }
  });
  INFO(o.reason());
  REQUIRE(silenced);
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  CHECK(o.reason().rfind("approach: manipulator", 0) == 0);
  CHECK(o.reason().find("motion stopped") != std::string::npos);
  // After the first unanswered request, nothing more was sent to move it.
  const auto req = rig.mm3a->requests();
  int moves_after = 0;
  for (std::size_t i = requests_at_silence; i < req.size(); ++i)
    if (req[i].rfind("coarse", 0) == 0) ++moves_after;
  CHECK(moves_after <= 1);
  CHECK(o.after.max_finger_force_un <= 8.0);
}

TEST_CASE("pick-and-place: a gripper that does not close fails the grasp",
          "[integration][faults][pick-and-place]") {
  PickPlaceRig rig({.seed = 6});
  rig.gripper_plant->stuck = true;
  const Outcome o = rig.run();
  INFO(o.reason());
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  CHECK(o.reason().rfind("grasp: ", 0) == 0);
  CHECK(o.reason().find("do not close") != std::string::npos);
  CHECK(o.after.held_part == -1);
  CHECK(o.after.max_finger_force_un <= 8.0);
}

TEST_CASE("pick-and-place: a cancel mid-carry leaves the devices where they are",
          "[integration][faults][pick-and-place]") {
  PickPlaceRig rig({.seed = 7});
  int carry = 0;
  std::string run_id;
  const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
    if (p.message().rfind("carry:", 0) == 0 && ++carry == 2) (void)rig.runner->cancel(p.run_id());
  });
  INFO(o.reason());
  REQUIRE(carry >= 2);
  CHECK(o.result.state() == pb::TASK_STATE_CANCELLED);
  const Pose end = pose_of(*rig.world);
  std::this_thread::sleep_for(100ms);
  CHECK(pose_of(*rig.world) == end);
  // The gripper holds: the part is still between the jaws.
  CHECK(o.after.held_part >= 0);
  CHECK(o.after.max_finger_force_un <= 8.0);
}
