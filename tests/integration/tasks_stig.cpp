// autostigmate and autofocus-stigmate through client_lib against an image server on the
// simulator (virtual clock, astigmatism preset visible_10kx) and a control server; accuracy
// against the simulator's truth. The seed sweep of docs/results/focus.md ("Stigmation") is the
// hidden case "[sweep]": test_integration_tasks_stig "[sweep]".
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>

#include <fmt/format.h>
#include <catch2/catch.hpp>

#include "semservo/vision/sharpness.hpp"
#include "sim_tasks_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
using test::SimRigOptions;
using test::SimTasksRig;

namespace {
void set(client::Client& c, const char* name, double v) { test::set_sem_param(c, name, v); }
double get(client::Client& c, const char* name) { return test::get_sem_param(c, name); }
/// Mean normalised variance of two fresh frames.
double sharpness_now(client::Client& c) {
  double s = 0;
  for (int i = 0; i < 2; ++i) {
    auto f = c.grab(true);
    REQUIRE(f.ok());
    s += vision::sharpness((*f)->image, vision::SharpnessFunction::normalized_variance);
  }
  return s / 2;
}
SimRigOptions astigmatic(std::uint64_t seed) {
  return {256, 2000, "astigmatism = \"visible_10kx\"\ndrift = \"none\"", {}, seed};
}
/// Offsets of 30..40 % with a sign per axis, drawn from the seed.
std::pair<double, double> offsets(std::uint64_t seed) {
  std::mt19937 rng(static_cast<unsigned>(seed * 7919));
  std::uniform_real_distribution<double> mag(30, 40);
  std::bernoulli_distribution sign(0.5);
  const double dx = mag(rng) * (sign(rng) ? 1 : -1);
  const double dy = mag(rng) * (sign(rng) ? 1 : -1);
  return {dx, dy};
}

struct StigOutcome {
  bool succeeded = false;
  double err_x = NAN, err_y = NAN, err_focus = NAN, frames = NAN, confidence = NAN;
  double sharp_ratio = NAN;  ///< sharpness at the result / at the truth's best stigmators
  std::string reason;
};

/// Runs `task` from stigmators (dx, dy) off the truth and, for autofocus-stigmate, the focus
/// `df` steps off; compares the result with the truth at the end.
StigOutcome run_stig(std::uint64_t seed, const std::string& task, double df) {
  SimTasksRig rig(astigmatic(seed));
  auto c = rig.client();
  set(*c, "wd_mm", rig.world().truth().wd_mm);  // focused: the best stigmators there
  const sim::Truth t0 = rig.world().truth();
  const auto [dx, dy] = offsets(seed);
  set(*c, "stigmator_x", t0.best_stigmator_x + dx);
  set(*c, "stigmator_y", t0.best_stigmator_y + dy);
  if (df != 0) set(*c, "focus_step", std::round(t0.best_focus_step + df));
  client::TaskClient tasks(*c);
  const bool verbose = std::getenv("SEMSERVO_STIG_VERBOSE") != nullptr;
  auto r = tasks.run(task, {}, 120s, [&](const pb::TaskProgress& p) {
    if (verbose) std::printf("  %s\n", p.message().c_str());
  });
  REQUIRE(r.ok());
  StigOutcome o;
  o.reason = r->status().reason();
  o.succeeded = r->state() == pb::TASK_STATE_SUCCEEDED;
  const auto& m = r->metrics();
  if (m.count("frames")) o.frames = m.at("frames");
  if (m.count("confidence")) o.confidence = m.at("confidence");
  const sim::Truth t = rig.world().truth();
  o.err_x = get(*c, "stigmator_x") - t.best_stigmator_x;
  o.err_y = get(*c, "stigmator_y") - t.best_stigmator_y;
  // The focal plane in force (after the lens play), against the true best focus.
  o.err_focus = rig.world().focus_curve().step_for_wd(t.focal_plane_wd_mm) - t.best_focus_step;
  if (o.succeeded) {
    const double s = sharpness_now(*c);
    const double sx = get(*c, "stigmator_x"), sy = get(*c, "stigmator_y");
    set(*c, "stigmator_x", t.best_stigmator_x);
    set(*c, "stigmator_y", t.best_stigmator_y);
    // The truth-best frame: the stigmators at the truth's best, the lens where the run left it
    // (its focus is judged by err_focus).
    o.sharp_ratio = s / sharpness_now(*c);
    set(*c, "stigmator_x", sx);
    set(*c, "stigmator_y", sy);
    if (verbose) {
      const double again = sharpness_now(*c);
      const sim::Truth ta = rig.world().truth();
      std::printf("  result again: %.4f (first %.4f); residual %.3f um, frame stig %.2f\n", again,
                  s, ta.residual_astig_um, get(*c, "stigmator_x"));
    }
  }
  std::printf(
      "%s seed %llu: start off %+.1f/%+.1f %% -> err %+.2f/%+.2f %%, focus err %+.2f steps, %.0f "
      "frames, conf %.2f, sharpness %.3f of the truth's best%s%s\n",
      task.c_str(), static_cast<unsigned long long>(seed), dx, dy, o.err_x, o.err_y, o.err_focus,
      o.frames, o.confidence, o.sharp_ratio, o.succeeded ? "" : ": ",
      o.succeeded ? "" : o.reason.c_str());
  return o;
}

bool within(const StigOutcome& o, double max_frames) {
  return o.succeeded && std::abs(o.err_x) <= 3 && std::abs(o.err_y) <= 3 && o.frames <= max_frames;
}
}  // namespace

TEST_CASE("autostigmate from 30-40 % off ends within 3 % of the truth in 30 frames",
          "[integration][tasks][stigmation]") {
  for (std::uint64_t seed : {1, 2}) {
    const StigOutcome o = run_stig(seed, "autostigmate", 0);
    INFO("seed " << seed << ": " << o.reason);
    REQUIRE(o.succeeded);
    CHECK(std::abs(o.err_x) <= 3);
    CHECK(std::abs(o.err_y) <= 3);
    CHECK(o.frames <= 30);
    CHECK(o.confidence > 0.5);
    CHECK(o.sharp_ratio >= 0.95);  // within 5 % of the truth-best frame's sharpness
  }
}

TEST_CASE("autofocus-stigmate from 80 steps and 30 % off ends within 1 step and 3 %",
          "[integration][tasks][stigmation]") {
  const StigOutcome o = run_stig(3, "autofocus-stigmate", -80);
  INFO(o.reason);
  REQUIRE(o.succeeded);
  CHECK(std::abs(o.err_focus) <= 1);
  CHECK(std::abs(o.err_x) <= 3);
  CHECK(std::abs(o.err_y) <= 3);
  CHECK(o.frames <= 45);
  CHECK(o.sharp_ratio >= 0.95);
}

// A field of noise only (detector noise 500x, contrast 0): refused with the gate's reason, and
// the stigmators and lens as they were.
TEST_CASE("autostigmate refuses a blank field and restores the start values",
          "[integration][tasks][stigmation]") {
  SimTasksRig rig({256, 2000, "detector_noise = 10\nastigmatism = \"visible_10kx\"", {}});
  auto c = rig.client();
  set(*c, "contrast", 0);
  set(*c, "stigmator_x", 12);
  set(*c, "stigmator_y", -7);
  const double wd0 = get(*c, "wd_mm");
  client::TaskClient tasks(*c);
  for (const char* task : {"autostigmate", "autofocus-stigmate"}) {
    auto r = tasks.run(task, {}, 60s);
    REQUIRE(r.ok());
    INFO(task << ": " << r->status().reason());
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(r->status().reason(), Catch::Contains("refused"));
    CHECK(get(*c, "stigmator_x") == 12);
    CHECK(get(*c, "stigmator_y") == -7);
    CHECK(get(*c, "wd_mm") == Approx(wd0).epsilon(1e-9));
  }
}

// Already stigmated: the result stays within the fine spacing of the start, where the final frame
// may not be sharper than the start, only not worse; the run succeeds and stays at the truth.
TEST_CASE("autostigmate on a stigmated field keeps it", "[integration][tasks][stigmation]") {
  SimTasksRig rig(astigmatic(4));
  auto c = rig.client();
  set(*c, "wd_mm", rig.world().truth().wd_mm);
  const sim::Truth t0 = rig.world().truth();
  set(*c, "stigmator_x", t0.best_stigmator_x);
  set(*c, "stigmator_y", t0.best_stigmator_y);
  client::TaskClient tasks(*c);
  auto r = tasks.run("autostigmate", {}, 60s);
  REQUIRE(r.ok());
  INFO(r->status().reason());
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const sim::Truth t = rig.world().truth();
  CHECK(std::abs(get(*c, "stigmator_x") - t.best_stigmator_x) <= 3);
  CHECK(std::abs(get(*c, "stigmator_y") - t.best_stigmator_y) <= 3);
  CHECK(r->metrics().at("final_sharpness") >= 0.98 * r->metrics().at("start_sharpness"));
}

TEST_CASE("stigmation tasks reject a budget below their schedule",
          "[integration][tasks][stigmation]") {
  SimTasksRig rig({128, 1000, "", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = tasks.run("autostigmate", {{"max_frames", std::int64_t{10}}}, 30s);
  REQUIRE(r.ok());
  CHECK(r->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(r->status().reason(), Catch::Contains("max_frames 10"));
}

// The seed sweep of docs/results/focus.md: 10 seeds of each task.
// One run, for a look at its frames: SEMSERVO_STIG_SEED=N SEMSERVO_STIG_VERBOSE=1 ... "[one]".
TEST_CASE("stigmation one run", "[.][one]") {
  const char* seed = std::getenv("SEMSERVO_STIG_SEED");
  const std::uint64_t n = seed ? std::strtoull(seed, nullptr, 10) : 1;
  (void)run_stig(n, "autofocus-stigmate", n % 2 ? -80 : 80);
}

TEST_CASE("stigmation seed sweep", "[.][sweep]") {
  int ok_stig = 0, ok_joint = 0;
  for (std::uint64_t seed = 1; seed <= 10; ++seed)
    ok_stig += within(run_stig(seed, "autostigmate", 0), 30);
  for (std::uint64_t seed = 1; seed <= 10; ++seed)
    ok_joint += within(run_stig(seed, "autofocus-stigmate", seed % 2 ? -80 : 80), 45);
  std::printf("autostigmate %d/10 within 3 %% in <= 30 frames; autofocus-stigmate %d/10\n", ok_stig,
              ok_joint);
  CHECK(ok_stig >= 9);
  CHECK(ok_joint >= 9);
}
