// The tasks over the external-scan backend (`--daq sim --column remcon:...`: semservo's own
// waveform played by the simulated DAQ, the column set through the RemCon32 driver and its fake)
// against the same tasks over the sim backend, same seeds, both scored against the simulator's
// truth. A task's error over external scan must be within 20 % of its error over the sim
// backend, or within 20 % of the task's own tolerance of it (errors far inside the tolerance
// differ by the noise of the run, not by the scan path).
#include <cmath>
#include <cstdio>

#include <catch2/catch.hpp>

#include "drift_truth.hpp"
#include "external_scan_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
using test::BackendRig;
using test::BackendRigOptions;

namespace {

std::string why(const pb::TaskResult& r) { return r.status().reason(); }

pb::TaskResult run_ok(client::TaskClient& tasks, const std::string& name,
                      const client::TaskParams& params, std::chrono::seconds timeout = 90s) {
  auto r = tasks.run(name, params, timeout);
  INFO(name << ": " << (r.ok() ? why(*r) : r.error().message()));
  REQUIRE(r.ok());
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  return *r;
}

void check_within_20_percent(const char* task, double err_ext, double err_sim, double tolerance) {
  std::printf("%s: error by truth %.4f over external-scan, %.4f over sim (tolerance %.3g)\n", task,
              err_ext, err_sim, tolerance);
  INFO(task << ": external-scan " << err_ext << ", sim " << err_sim);
  CHECK(err_ext <= std::max(1.2 * err_sim, err_sim + 0.2 * tolerance));
  CHECK(err_ext <= tolerance);
}

/// Autofocus from a far start: |focus step found - true best focus step|.
double autofocus_error(const std::string& backend, std::uint64_t seed) {
  BackendRigOptions o;
  o.backend = backend;
  o.seed = seed;
  BackendRig rig(o);
  auto c = rig.client();
  const double truth = rig.world->truth().best_focus_step;
  const double start = std::round(std::clamp(truth - 250, 573.0, 1218.0));
  REQUIRE(c->set_param("focus_step", start).ok());
  client::TaskClient tasks(*c);
  auto r = run_ok(tasks, "autofocus", {});
  std::printf("autofocus over %s (seed %llu): start %.0f truth %.2f -> %.0f in %.0f frames\n",
              backend.c_str(), static_cast<unsigned long long>(seed), start, truth,
              r.metrics().at("focus_step"), r.metrics().at("frames"));
  return std::abs(r.metrics().at("focus_step") - truth);
}

/// Drift compensation under strong drift: RMS distance of the trajectory from the true drift.
double drift_error(const std::string& backend) {
  BackendRigOptions o;
  o.backend = backend;
  o.sim_table = "drift = \"strong\"";
  o.focus_first = true;
  BackendRig rig(o);
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = run_ok(tasks, "drift-compensation", {{"frames", std::int64_t{30}}});
  const auto rows = test::read_trajectory(std::filesystem::path(r.run_dir()) / "trajectory.csv");
  double span = 0;
  const double rms = test::rms_vs_truth(rows, r, "strong", span);
  std::printf("drift-compensation over %s: true drift up to %.2f px, RMS error %.3f px\n",
              backend.c_str(), span, rms);
  CHECK(span > 0.5);  // there was drift to track
  return rms;
}

struct ServoErrors {
  double rotation_deg = 0;  ///< |calibrated stage rotation - the true 2 deg|
  double position_px = 0;   ///< true distance from the taught position after position-fourier
};

/// calibrate-stage, then teach, move away and servo back with position-fourier.
ServoErrors servo_errors(const std::string& backend, std::uint64_t seed) {
  BackendRigOptions o;
  o.backend = backend;
  o.dwell_ns = 1440;
  o.sim_table = "specimen = \"microparts\"\ndrift = \"none\"\nmagnification = 300";
  o.seed = seed;
  o.stage = true;
  o.focus_first = true;
  BackendRig rig(o);
  auto c = rig.client();
  client::TaskClient tasks(*c);
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  auto cal = run_ok(tasks, "calibrate-stage", {{"step_um", 4.0}});
  ServoErrors e;
  e.rotation_deg =
      std::abs(std::abs(cal.metrics().at("rotation_deg")) - rig.world->config().stage_rotation_deg);
  run_ok(tasks, "stage-move", {{"x", 40.0}, {"y", 40.0}});
  rig.world->advance_time_s(10);  // the platform creeps to rest before I* is taught
  run_ok(tasks, "teach", {});
  const auto p_star = rig.world->true_stage_um();
  run_ok(tasks, "stage-move", {{"x", 52.0}, {"y", 34.0}});
  run_ok(tasks, "position-fourier", {});
  const auto p = rig.world->true_stage_um();
  const double pixel_um = rig.world->truth().pixel_size_nm * 1e-3;
  e.position_px = std::hypot(p[0] - p_star[0], p[1] - p_star[1]) / pixel_um;
  std::printf(
      "servo over %s: calibrated rotation off by %.3f deg, position-fourier %.3f px "
      "from I* by truth\n",
      backend.c_str(), e.rotation_deg, e.position_px);
  return e;
}

}  // namespace

TEST_CASE("autofocus over external scan + RemCon32 is as accurate as over the sim backend",
          "[integration][external_scan][focus]") {
  double ext = 0, sim = 0;
  for (std::uint64_t seed : {1, 2}) {
    ext += autofocus_error("external-scan", seed) / 2;
    sim += autofocus_error("sim", seed) / 2;
  }
  check_within_20_percent("autofocus (focus steps, mean of 2 seeds)", ext, sim, 1.0);
}

TEST_CASE(
    "drift-compensation over external scan + RemCon32 is as accurate as over the sim "
    "backend",
    "[integration][external_scan][drift]") {
  check_within_20_percent("drift-compensation (px RMS)", drift_error("external-scan"),
                          drift_error("sim"), 0.1);
}

TEST_CASE(
    "calibrate-stage and position-fourier over external scan + RemCon32 are as accurate "
    "as over the sim backend",
    "[integration][external_scan][servo]") {
  // One run's error moves with the frames the virtual clock hands the task (0.03-1.3 deg, 0.01-
  // 0.06 px over runs of one seed), so the two backends are compared by their means over seeds.
  ServoErrors ext, sim;
  for (std::uint64_t seed : {7, 8, 9}) {
    const auto e = servo_errors("external-scan", seed), s = servo_errors("sim", seed);
    ext.rotation_deg += e.rotation_deg / 3, ext.position_px += e.position_px / 3;
    sim.rotation_deg += s.rotation_deg / 3, sim.position_px += s.position_px / 3;
  }
  check_within_20_percent("calibrate-stage (rotation, deg, mean of 3 seeds)", ext.rotation_deg,
                          sim.rotation_deg, 3.0);
  check_within_20_percent("position-fourier (px by truth, mean of 3 seeds)", ext.position_px,
                          sim.position_px, 0.1);
}

TEST_CASE(
    "external scan refuses, naming the backend, a parameter neither the column nor the "
    "scan generator sets, and a dwell the DAQ cannot play",
    "[integration][external_scan]") {
  SECTION("no column: the lens and gun parameters are refused, the generator's still set") {
    BackendRigOptions o;
    o.column = false;
    BackendRig rig(o);
    auto c = rig.client();
    for (const auto& [name, v] : std::vector<std::pair<const char*, double>>{
             {"beam_kv", 10}, {"wd_mm", 8}, {"focus_step", 800}, {"stigmator_x", 5}}) {
      auto r = c->set_param(name, v);
      INFO(name);
      REQUIRE_FALSE(r.ok());
      CHECK_THAT(r.error().message(), Catch::Contains("external-scan") && Catch::Contains(name) &&
                                          Catch::Contains("no column") &&
                                          Catch::Contains("scan generator cannot"));
    }
    CHECK(c->set_param("scan_rotation_deg", 10).ok());
    CHECK(c->set_param("brightness", 60).ok());       // detector offset in the reducer
    CHECK(c->set_param("magnification", 2000).ok());  // recorded from the panel
  }
  SECTION("the RemCon32 column: a dwell under the DAQ's rate names the shortest one") {
    BackendRig rig({});
    auto c = rig.client();
    auto r = c->set_param("dwell_ns", 100);  // the simulated board: 500 ns per AO sample
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("external-scan") && Catch::Contains("dwell"));
    CHECK_THAT(r.error().message(), Catch::Contains("500"));
    auto area = c->set_param("scan_x", 300);  // outside the 256 px raster
    REQUIRE_FALSE(area.ok());
    CHECK_THAT(area.error().message(), Catch::Contains("external-scan"));
    CHECK(c->set_param("dwell_ns", 1000).ok());
  }
}
