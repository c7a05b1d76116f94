// Fault injection into pick-and-place (pick_place_rig.hpp): a frozen image stream, a
// manipulator that falls silent, a gripper whose jaws do not close, a force over the limit that
// the task did not command, and a cancel. Each time the run stops its motion (no command after
// the fault shows), fails with the phase and a clear reason (or ends cancelled), and the finger
// force the task commands stays under its limit.
#include <regex>
#include <set>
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

TEST_CASE("pick-and-place: a force over max_force_un stops motion and opens the jaws",
          "[integration][faults][pick-and-place]") {
  // Mid-carry the manipulator slips down 16.5 um by itself (a stick-slip drive can, under
  // load): the held part, lifted 15 um, is pressed 1.5 um into the substrate and the fingers
  // read about 12 uN, over the 8 uN limit. The task did not command it; it must see it at its
  // next force reading, stop, open the jaws 1 um and fail naming the force.
  PickPlaceRig rig({.seed = 8});
  int carry = 0;
  bool slipped = false;
  // Where everything stood when the task next talked to the gripper's DAQ (its force reading):
  // the stage move it had decided on from the frame before the slip may already be done.
  std::optional<Pose> at_slip;
  rig.daq_tap->on_call = [&] {
    if (slipped && !at_slip) at_slip = pose_of(*rig.world);
  };
  const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
    if (p.message().rfind("carry:", 0) == 0 && ++carry == 3) {
      rig.world->move_manipulator_steps(2, std::lround(16.5 / 0.02));
      slipped = true;
    }
  });
  INFO(o.reason());
  REQUIRE(at_slip.has_value());
  CHECK(o.after.max_finger_force_un > 8.0);  // the fault really pressed past the limit
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  CHECK(std::regex_search(o.reason(),
                          std::regex("^carry: force [0-9.]+ uN over max_force_un 8.00 uN: motion "
                                     "stopped, jaws opened from [0-9.]+ to [0-9.]+ um")));
  // From that reading on nothing moved but the jaws, which opened by at most 1 um.
  const Pose end = pose_of(*rig.world);
  CHECK(end.gripper == at_slip->gripper);
  CHECK(end.stage_v == at_slip->stage_v);
  CHECK(std::abs(end.gap_um - at_slip->gap_um) <= 1.0 + 1e-9);
  CHECK_FALSE(o.after.collision);
}

namespace {

enum class Fault { frozen, silent_manipulator, gripper_unplugged };

const char* fault_name(Fault f) {
  switch (f) {
    case Fault::frozen:
      return "frozen frames";
    case Fault::silent_manipulator:
      return "silent manipulator";
    case Fault::gripper_unplugged:
      return "gripper DAQ unplugged";
  }
  return "?";
}

/// What the reason must say for each fault.
bool reason_names(Fault f, const std::string& r) {
  const auto has = [&](const char* s) { return r.find(s) != std::string::npos; };
  switch (f) {
    case Fault::frozen:
      return has("frozen image stream") || has("no new frame");
    case Fault::silent_manipulator:
      return has("manipulator") && has("motion stopped");
    case Fault::gripper_unplugged:
      return has("gripper") && has("motion stopped");
  }
  return false;
}

struct Injection {
  bool done = false;
  /// By truth, when the task first talked to the faulted device (or, frozen, when it was first
  /// handed a repeated frame). Commands sent between the injection and then could not know.
  std::optional<Pose> touched;
  std::size_t mm3a_requests = 0;
};

void inject(PickPlaceRig& rig, Fault f, Injection& in) {
  in.done = true;
  const auto take = [&rig, &in] {
    if (!in.touched) in.touched = pose_of(*rig.world);
  };
  switch (f) {
    case Fault::frozen:
      rig.frames->on_first_repeat = take;
      rig.frames->freeze = true;
      break;
    case Fault::silent_manipulator:
      in.mm3a_requests = rig.mm3a->requests().size();
      rig.mm3a_tap->on_call = take;
      rig.mm3a->set_silent(true);
      break;
    case Fault::gripper_unplugged:
      rig.daq_tap->on_call = take;
      rig.daq->set_unplugged(true);
      break;
  }
}

/// A run that failed on the fault: the reason names the phase and the fault, and nothing moved
/// once the task met the fault, but for the one manipulator command in flight (a silent MM3A
/// still moves on the command whose counter read it then waits for in vain).
void check_stopped_on_fault(PickPlaceRig& rig, Fault f, const std::string& phase,
                            const Injection& in, const Outcome& o) {
  CHECK(o.result.state() == pb::TASK_STATE_FAILED);
  CHECK(o.reason().rfind(phase + ": ", 0) == 0);
  CHECK(reason_names(f, o.reason()));
  REQUIRE(in.touched.has_value());
  const Pose end = pose_of(*rig.world);
  if (f != Fault::silent_manipulator) {
    CHECK(end == *in.touched);
    return;
  }
  CHECK(end.stage_v == in.touched->stage_v);
  CHECK(end.gap_um == in.touched->gap_um);
  const auto req = rig.mm3a->requests();
  int moves_after = 0;
  for (std::size_t i = in.mm3a_requests; i < req.size(); ++i)
    if (req[i].rfind("coarse", 0) == 0) ++moves_after;
  CHECK(moves_after <= 1);
  if (moves_after == 0) CHECK(end.gripper == in.touched->gripper);
}

}  // namespace

// Each fault injected in each phase, at the phase's first progress message after
// "<phase>: started". The frames are checked on every frame and the manipulator and the gripper's
// force sensor on every frame (Cell::health), so every fault acts in every phase that takes a
// frame or sends a command after it is set.
// Where a fault cannot act (kCannotAct; the run may then succeed or fail for another reason, and
// only a success the truth contradicts is an error): verify, whose one message after "started"
// is its final report, sent after its last frame and command. So verify is also injected at its
// first report, "verify: started" (the row "verify@started"), where every fault acts.
// The gripper that does not close (TestGripperPlant::stuck) acts only while the jaws close, in
// grasp; its own test above covers it. Here the gripper stops answering altogether (its DAQ
// unplugged), which the rig allows at any moment.
TEST_CASE("pick-and-place: faults injected in each phase stop motion and fail the phase",
          "[integration][faults][pick-and-place]") {
  struct Trigger {
    std::string phase;
    bool at_started = false;  ///< at "<phase>: started" rather than the message after it
    std::string name() const { return at_started ? phase + "@started" : phase; }
  };
  const std::vector<Trigger> triggers = {{"locate"}, {"align"},   {"approach"}, {"grasp"},
                                         {"carry"},  {"release"}, {"verify"},   {"verify", true}};
  const std::vector<Fault> faults = {Fault::frozen, Fault::silent_manipulator,
                                     Fault::gripper_unplugged};
  const std::set<std::string> kCannotAct = {"verify"};
  for (const Fault f : faults)
    for (const Trigger& t : triggers) {
      DYNAMIC_SECTION(t.name() << " x " << fault_name(f)) {
        PickPlaceRig rig({.seed = 5});
        Injection in;
        const std::string started = t.phase + ": started";
        const Outcome o = rig.run({}, [&](const pb::TaskProgress& p) {
          if (!in.done && p.message().rfind(t.phase + ": ", 0) == 0 &&
              (p.message() == started) == t.at_started)
            inject(rig, f, in);
        });
        INFO(t.name() << " x " << fault_name(f) << ": " << o.reason());
        fmt::print("  {} x {}: injected={} state={} reason: {}\n", t.name(), fault_name(f), in.done,
                   pb::TaskState_Name(o.result.state()), o.reason());
        REQUIRE(in.done);
        CHECK(o.after.max_finger_force_un <= 8.0);
        if (kCannotAct.contains(t.name())) {
          // A success must be one by truth: the part placed at the target, at the tolerances of
          // tasks_pick_place.cpp.
          if (o.succeeded()) {
            CHECK(o.placement_error_um <= 0.5);
            CHECK(o.angle_error_deg <= 1.0);
          }
          continue;
        }
        check_stopped_on_fault(rig, f, t.phase, in, o);
      }
    }
}
