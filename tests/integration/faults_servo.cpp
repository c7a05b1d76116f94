// Fault injection during visual servoing, on the simulator with the fake NV 40/3 (see
// servo_rig.hpp): the image stream freezes, the stage accepts commands but does not move, and
// the servo task is cancelled or its control server stopped mid-move. Each time motion stops,
// the run ends with a final state and a reason, and the stage stays inside its limits.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <mutex>
#include <thread>

#include <catch2/catch.hpp>

#include <fmt/format.h>

#include "servo_rig.hpp"

using namespace semservo;
using namespace semservo::servo_test;

namespace {

/// Starts after this much virtual time: the stage_noop window of the no-op stage case.
constexpr double kNoopFrom_s = 100000;

/// Every commanded voltage a run reported, and how many progress messages it sent.
struct Watch {
  std::mutex m;
  std::vector<std::array<double, 2>> v;
  std::atomic<int> progress{0};
  std::string last_message;
  client::TaskClient::ProgressFn fn() {
    return [this](const pb::TaskProgress& p) {
      std::lock_guard lk(m);
      ++progress;
      if (!p.message().empty()) last_message = p.message();
      auto x = p.metrics().find("x_v"), y = p.metrics().find("y_v");
      if (x != p.metrics().end() && y != p.metrics().end()) v.push_back({x->second, y->second});
    };
  }
  double max_step_from(const std::array<double, 2>& from) {
    std::lock_guard lk(m);
    double d = 0;
    for (const auto& s : v) d = std::max(d, std::hypot(s[0] - from[0], s[1] - from[1]));
    return d;
  }
};

/// Calibrates at (40, 40) V, teaches I* there and moves away to (x, y) V.
void prepare(client::TaskClient& tasks, double x, double y) {
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
  run_ok(tasks, "teach", {});
  run_ok(tasks, "stage-move", {{"x", x}, {"y", y}});
}

/// A servo rig calibrated and taught at (40, 40) V, then moved away to (70, 20) V, with a task
/// client logged in.
struct MovedAwayRig {
  ServoRig rig;
  std::unique_ptr<client::Client> c = rig.client();
  client::TaskClient tasks{*c};
  MovedAwayRig() { prepare(tasks, 70, 20); }
};

/// Waits for `n` progress messages of a run (at most `timeout`).
bool wait_progress(Watch& w, int n, std::chrono::milliseconds timeout = 20s) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (w.progress < n && std::chrono::steady_clock::now() < end) std::this_thread::sleep_for(5ms);
  return w.progress >= n;
}

/// The stage's commanded voltages as the simulator holds them.
std::array<double, 2> stage_v(const ServoRig& rig) {
  return {rig.world->stage_voltage_v(0), rig.world->stage_voltage_v(1)};
}

void check_inside_limits(const ServoRig& rig) {
  for (int a = 0; a < 2; ++a) {
    CHECK(rig.world->stage_voltage_v(a) >= -20);
    CHECK(rig.world->stage_voltage_v(a) <= 130);
  }
}

/// A creeping servo (tiny gain, many iterations) that keeps moving until something stops it.
client::TaskParams creeping() {
  return {{"gain_0", 0.02},
          {"gain_inf", 0.02},
          {"max_iterations", std::int64_t{1000}},
          {"frame_timeout_ms", std::int64_t{800}}};
}

/// A creeping position-fourier run followed on a thread of its own until join() (or the end of
/// the scope): its progress in `watch`, its result in `result` once joined.
class CreepingRun {
 public:
  Watch watch;
  core::Result<pb::TaskResult> result = core::Error(core::Errc::internal, "not finished");
  std::string run_id;

  explicit CreepingRun(client::TaskClient& tasks, std::chrono::milliseconds wait_for = 30s) {
    auto s = tasks.start("position-fourier", creeping());
    REQUIRE(s.ok());
    run_id = s->run_id();
    waiter_ = std::thread(
        [this, &tasks, wait_for] { result = tasks.wait(run_id, wait_for, watch.fn()); });
  }
  ~CreepingRun() { join(); }
  void join() {
    if (waiter_.joinable()) waiter_.join();
  }

 private:
  std::thread waiter_;
};

}  // namespace

TEST_CASE(
    "faults: the image stream freezes during visual servoing: motion stops and the run fails with "
    "a reason",
    "[integration][faults][servo]") {
  MovedAwayRig moved;
  ServoRig& rig = moved.rig;
  client::TaskClient& tasks = moved.tasks;
  CreepingRun run(tasks);
  REQUIRE(wait_progress(run.watch, 3));
  // Frames stop: the scan fails from now on, the image server and its link stay up.
  rig.world->interrupt();
  const auto frozen = std::chrono::steady_clock::now();
  std::this_thread::sleep_for(1s);
  const auto v_after_1s = stage_v(rig);
  std::this_thread::sleep_for(1500ms);
  CHECK(stage_v(rig) == v_after_1s);  // no command after the first second without frames
  run.join();
  const double took_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - frozen).count();
  const auto& result = run.result;
  REQUIRE(result.ok());
  INFO(result->status().reason());
  CHECK(result->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(result->status().reason(), Catch::Contains("no frame"));
  CHECK(took_s < 10);  // (max_lost_frames + 1) frame timeouts, not the 30 s wait
  CHECK(stage_v(rig) == v_after_1s);
  check_inside_limits(rig);
  auto st = moved.c->status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());  // the link is up: it was the frames that stopped
}

TEST_CASE(
    "faults: frozen frames (one image repeated under new sequence numbers) are detected and a "
    "servo task refuses",
    "[integration][faults][servo]") {
  // The simulator's [[freeze]] fault: from its second frame on, every frame repeats the first
  // image (and its scan start, virtual time 0) under a new sequence number, as fast as the first
  // frame rendered; the image server and link stay up.
  ServoRig rig("[[sim.faults.freeze]]\nfrom_frame = 1\ncount = 1000000000000\n");
  auto c = rig.client();
  client::TaskClient tasks(*c);
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  // Concluded from max_repeated_frames repeats in a row (default 5), long before the frame
  // timeout; then, with that count out of reach, from the repeats seen when the timeout expires.
  const std::pair<client::TaskParams, const char*> runs[] = {
      {{{"step_um", 4.0}}, "5 frames in a row"},
      {{{"step_um", 4.0},
        {"max_repeated_frames", std::int64_t{1000}},
        {"frame_timeout_ms", std::int64_t{1000}}},
       "no fresh frame within 1000 ms"}};
  for (const auto& [params, why] : runs) {
    INFO(why);
    const auto v0 = stage_v(rig);
    Watch w;
    const auto t0 = std::chrono::steady_clock::now();
    auto r = tasks.run("calibrate-stage", params, 30s, w.fn());
    const double took_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    REQUIRE(r.ok());
    INFO(r->status().reason());
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(r->status().reason(), Catch::Contains("frozen image stream"));
    CHECK_THAT(r->status().reason(), Catch::Contains(why));
    CHECK_THAT(r->status().reason(), Catch::Contains("repeated an earlier scan"));
    CHECK_THAT(r->status().reason(), Catch::Contains("motion stopped at (40.00, 40.00) V"));
    CHECK(took_s < 10);
    // Every frame after the one the link held at the start repeats its scan, so the task refuses
    // before its first move: no calibration step reported, no command at all, and none later.
    CHECK(w.v.empty());
    const auto v_end = stage_v(rig);
    CHECK(v_end == v0);
    std::this_thread::sleep_for(1s);
    CHECK(stage_v(rig) == v_end);
    check_inside_limits(rig);
  }
  auto st = c->status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());  // frames kept coming: they were the same image
}

TEST_CASE(
    "faults: a no-op stage during servoing is noticed and the run stops with a reason, short of a "
    "limit",
    "[integration][faults][servo]") {
  // The stage ignores every voltage from kNoopFrom_s of simulated time on (readback still echoes).
  ServoRig rig(
      fmt::format("[[sim.faults.stage_noop]]\nstart_s = {}\nend_s = 1e300\n", kNoopFrom_s));
  auto c = rig.client();
  client::TaskClient tasks(*c);
  prepare(tasks, 55, 32);
  REQUIRE(rig.world->now_ns() * 1e-9 < kNoopFrom_s);
  rig.world->advance_time_s(kNoopFrom_s - rig.world->now_ns() * 1e-9 + 1);
  const auto truth0 = rig.truth_um();

  for (const char* method : {"position-fourier", "position-photometric"}) {
    INFO(method);
    const auto v0 = stage_v(rig);
    Watch w;
    auto r = tasks.run(method, {{"max_iterations", std::int64_t{200}}}, 60s, w.fn());
    REQUIRE(r.ok());
    INFO(r->status().reason());
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(r->status().reason(), Catch::Contains("does not follow"));
    // It stopped after a few commands: nowhere near a limit, and long before 200 iterations.
    const double drove_v = w.max_step_from(v0);
    WARN(method << ": stopped after " << w.progress << " progress messages, commands moved at most "
                << drove_v << " V from the start; reason: " << r->status().reason());
    CHECK(drove_v < 40);
    CHECK(w.progress < 30);
    check_inside_limits(rig);
    for (int a = 0; a < 2; ++a) {
      CHECK(rig.world->stage_voltage_v(a) > -19.5);
      CHECK(rig.world->stage_voltage_v(a) < 129.5);
    }
  }
  // The platform itself never moved.
  const auto truth1 = rig.truth_um();
  CHECK(std::hypot(truth1[0] - truth0[0], truth1[1] - truth0[1]) < 0.05);
}

TEST_CASE(
    "faults: a servo run cancelled or stopped mid-move leaves the stage where it is, inside its "
    "limits",
    "[integration][faults][servo]") {
  MovedAwayRig moved;
  ServoRig& rig = moved.rig;
  client::TaskClient& tasks = moved.tasks;

  // Cancelled by the operator.
  {
    CreepingRun run(tasks);
    REQUIRE(wait_progress(run.watch, 4));
    const auto t0 = std::chrono::steady_clock::now();
    REQUIRE_FALSE(tasks.cancel(run.run_id));
    run.join();
    const double took_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    const auto& result = run.result;
    REQUIRE(result.ok());
    CHECK(result->state() == pb::TASK_STATE_CANCELLED);
    CHECK_FALSE(result->status().reason().empty());
    CHECK(took_s < 2);
    const auto v_end = stage_v(rig);
    std::this_thread::sleep_for(1s);
    CHECK(stage_v(rig) == v_end);
    // It stopped where it was, not back at the start nor at I*.
    CHECK(std::abs(v_end[0] - 70) < 20);
    check_inside_limits(rig);
  }

  // The control server goes away mid-run (daemon stopped): motion stops with it.
  {
    CreepingRun run(tasks, 10s);
    REQUIRE(wait_progress(run.watch, 3));
    const auto t0 = std::chrono::steady_clock::now();
    rig.control->stop();
    const double stop_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    run.join();
    CHECK(stop_s < 5);
    const auto v_end = stage_v(rig);
    std::this_thread::sleep_for(1s);
    CHECK(stage_v(rig) == v_end);
    check_inside_limits(rig);
  }
}
