// The servo tasks end to end: the image server on the simulator (virtual clock) hosting the fake
// NV 40/3 on a pseudo-terminal, the control server driving it as its stage, everything through
// client_lib: calibrate, teach at A, move away, servo back with both methods; accuracy is scored
// against the simulator's true stage position when the task returns and 1 s of simulated time
// later. Losing the image server mid-servo stops motion.
#include <atomic>
#include <cmath>
#include <thread>

#include <catch2/catch.hpp>

#include "servo_rig.hpp"

using namespace semservo;
using namespace semservo::servo_test;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
namespace fs = std::filesystem;

namespace {

double px_between(const ServoRig& rig, const std::array<double, 2>& a,
                  const std::array<double, 2>& b) {
  return std::hypot(a[0] - b[0], a[1] - b[1]) / rig.pixel_um();
}

/// Waits until the simulator's clock (virtual: it advances as frames are scanned) has run `s`
/// seconds past `from_s`.
void wait_sim_time(const ServoRig& rig, double from_s, double s) {
  const auto give_up = std::chrono::steady_clock::now() + 30s;
  while (rig.world->truth().time_s < from_s + s && std::chrono::steady_clock::now() < give_up) {
    std::this_thread::sleep_for(5ms);
  }
  REQUIRE(rig.world->truth().time_s >= from_s + s);
}

}  // namespace

// Both laws with their default parameters (target 0.1 px), over several simulator seeds: each
// run settles in closed loop after converging and reports the residual it measured 1 s (scan
// time) after convergence; the true stage is within 0.1 px of where I* was scanned when the
// task returns and still 1 s of simulated time later, with nothing correcting the creep.
TEST_CASE(
    "Fourier and photometric servoing end within 0.1 px of the taught position by truth, 1 s after "
    "return",
    "[integration][servo]") {
  constexpr double kTargetPx = 0.1;
  for (const std::uint64_t seed : {7, 8, 9, 10}) {
    INFO("seed " << seed);
    ServoRig rig("", seed);
    auto c = rig.client();
    client::TaskClient tasks(*c);
    const double vx_a = 40, vy_a = 40;
    run_ok(tasks, "stage-move", {{"x", vx_a}, {"y", vy_a}});
    auto cal = run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
    // cVp against the simulator: the stage is rotated by 2 deg from the scan axes. The scale is
    // in px per model micrometre (nominal gain until identify-hysteresis runs), so only its axes'
    // ratio is physical: both axes have the same gain in the simulator.
    CHECK(std::abs(std::abs(metric(cal, "rotation_deg")) - 2.0) < 3.0);
    CHECK(metric(cal, "scale_x_px_per_um") ==
          Approx(metric(cal, "scale_y_px_per_um")).epsilon(0.1));

    for (const char* method : {"position-fourier", "position-photometric"}) {
      INFO(method);
      run_ok(tasks, "stage-move", {{"x", vx_a}, {"y", vy_a}});
      rig.world->advance_time_s(10);  // the operator records I* once the platform has crept to rest
      run_ok(tasks, "teach", {});
      const auto p_star = rig.truth_um();
      // Several micrometres away: about 8 um in x and -4 um in y.
      run_ok(tasks, "stage-move", {{"x", vx_a + 12}, {"y", vy_a - 6}});
      wait_sim_time(rig, rig.world->truth().time_s,
                    0.3);  // the simulated piezo responds on the scan clock
      const double away_px = px_between(rig, rig.truth_um(), p_star);
      CHECK(away_px > 3.0);
      Recorder rec;
      auto r = run_ok(tasks, method, {}, &rec);
      const double t_end = rig.world->truth().time_s;
      const double end_px = px_between(rig, rig.truth_um(), p_star);
      wait_sim_time(rig, t_end, 1.0);
      const double later_px = px_between(rig, rig.truth_um(), p_star);
      const double residual = metric(r, "residual_px");
      WARN("seed " << seed << " " << method << ": from " << away_px << " px in "
                   << metric(r, "iterations") << " iterations + " << metric(r, "hold_frames")
                   << " settling frames (" << metric(r, "hold_moves")
                   << " corrections); residual by image " << residual << " px "
                   << metric(r, "residual_after_ms") << " ms after convergence; truth " << end_px
                   << " px at return, " << later_px << " px 1 s (simulated) later; "
                   << r.frames_used() << " frames");
      CHECK(residual < kTargetPx);  // the task checked its own result ...
      CHECK(metric(r, "residual_after_ms") >= 1000);
      CHECK(std::abs(residual - end_px) < 0.05);  // ... and what it reports is what the truth says
      CHECK(end_px < kTargetPx);
      CHECK(later_px < kTargetPx);
      CHECK(metric(r, "iterations") <= 20);
      CHECK(r.frames_used() >=
            metric(r, "iterations") + metric(r, "hold_frames"));  // fresh frames only
      CHECK(rec.progress > 0);
      CHECK(rec.min_v >= -20);
      CHECK(rec.max_v <= 130);
      for (int a = 0; a < 2; ++a) {
        CHECK(rig.world->stage_voltage_v(a) >= -20);
        CHECK(rig.world->stage_voltage_v(a) <= 130);
      }
    }
  }
}

TEST_CASE("losing the image server during servoing stops motion and fails the run",
          "[integration][servo]") {
  ServoRig rig;
  auto c = rig.client();
  client::TaskClient tasks(*c);
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
  run_ok(tasks, "teach", {});
  run_ok(tasks, "stage-move", {{"x", 70.0}, {"y", 20.0}});
  std::atomic<int> seen{0};
  // A tiny gain keeps the loop creeping towards I* until the link goes.
  auto s = tasks.start("position-fourier", {{"gain_0", 0.02},
                                            {"gain_inf", 0.02},
                                            {"max_iterations", std::int64_t{1000}},
                                            {"frame_timeout_ms", std::int64_t{1000}}});
  REQUIRE(s.ok());
  std::thread waiter;
  core::Result<pb::TaskResult> result = core::Error(core::Errc::internal, "not finished");
  waiter = std::thread(
      [&] { result = tasks.wait(s->run_id(), 20s, [&](const pb::TaskProgress&) { ++seen; }); });
  const auto t_end = std::chrono::steady_clock::now() + 10s;
  while (seen < 3 && std::chrono::steady_clock::now() < t_end) std::this_thread::sleep_for(5ms);
  REQUIRE(seen >= 3);
  rig.image->stop();
  const auto killed = std::chrono::steady_clock::now();
  std::this_thread::sleep_for(1s);
  const double vx = rig.world->stage_voltage_v(0), vy = rig.world->stage_voltage_v(1);
  std::this_thread::sleep_for(1s);
  CHECK(rig.world->stage_voltage_v(0) == vx);  // nothing moved after the first second
  CHECK(rig.world->stage_voltage_v(1) == vy);
  waiter.join();
  const double s_to_end =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - killed).count();
  REQUIRE(result.ok());
  CHECK(result->state() == pb::TASK_STATE_FAILED);
  INFO(result->status().reason());
  CHECK_FALSE(result->status().reason().empty());
  CHECK(s_to_end < 10);
}

TEST_CASE("identify-hysteresis measures the piezo loop from images", "[integration][servo]") {
  ServoRig rig;
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = run_ok(tasks, "identify-hysteresis",
                  {{"step_v", 5.0}, {"operators", std::int64_t{12}}, {"axes", std::string("x")}});
  const double loop = metric(r, "x_loop_width_pct"), resid = metric(r, "x_pi_fit_residual_pct");
  const double range = metric(r, "x_range_um");
  WARN("x: loop " << loop << " %, PI fit residual " << resid << " %, range " << range << " um");
  // The simulated stage: about 100 um over -19..110 V with a 10-15 % loop (thesis fig. 5.7).
  CHECK(range == Approx(100).epsilon(0.3));
  CHECK(loop > 5);
  CHECK(loop < 25);
  CHECK(resid < 3);
  for (int a = 0; a < 2; ++a) CHECK(rig.world->stage_voltage_v(a) == Approx(-19).margin(0.01));
}
