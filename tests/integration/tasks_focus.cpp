// autofocus, depth and shape-from-focus through client_lib against an image server on the
// simulator (virtual clock) and a control server; accuracy against the simulator's truth.
#include <cmath>
#include <cstdio>

#include <fmt/format.h>
#include <catch2/catch.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/image_file.hpp"
#include "sim_tasks_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
using test::check_cancels_promptly;
using test::SimRigOptions;
using test::SimTasksRig;

namespace {
void set(client::Client& c, const char* name, double v) {
  auto r = c.set_param(name, v);
  INFO(name << " = " << v << ": " << (r.ok() ? "" : r.error().message()));
  REQUIRE(r.ok());
}
std::string why(const pb::TaskResult& r) { return r.status().reason(); }
double get(client::Client& c, const char* name) {
  auto r = c.get_param(name);
  REQUIRE(r.ok());
  const auto& v = r->value();
  return v.kind_case() == pb::Value::kInteger ? double(v.integer()) : v.number();
}
}  // namespace

TEST_CASE("autofocus (bracket) reaches the true best focus from a far start",
          "[integration][tasks][focus]") {
  SimTasksRig rig({});
  auto c = rig.client();
  const double truth = rig.world().truth().best_focus_step;
  for (double start : {truth - 250, truth + 150}) {
    start = std::round(std::clamp(start, 573.0, 1218.0));
    set(*c, "focus_step", start);
    const double dwell0 = get(*c, "dwell_ns");
    client::TaskClient tasks(*c);
    int progress = 0;
    auto r = tasks.run("autofocus", {}, 30s, [&](const pb::TaskProgress&) { ++progress; });
    REQUIRE(r.ok());
    INFO("start " << start << " truth " << truth << ": " << why(*r));
    REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
    const auto& m = r->metrics();
    const double err = m.at("focus_step") - truth;
    std::printf(
        "autofocus bracket: start %.0f truth %.2f -> %.0f (err %.2f steps) in %.0f frames, conf "
        "%.2f, sim %.2f s, wall %.2f s\n",
        start, truth, m.at("focus_step"), err, m.at("frames"), m.at("confidence"),
        m.at("sim_time_s"), m.at("wall_s"));
    CHECK(std::abs(err) <= 1.0);
    CHECK(m.at("frames") <= 20);
    CHECK(m.at("frames") >= 6);
    CHECK(progress >= m.at("frames"));
    CHECK(m.at("sim_time_s") > 0);
    CHECK(std::isfinite(m.at("wd_mm")));
    CHECK(m.at("confidence") > 0);
    // The user's scan settings are back, and the lens sits at the result.
    CHECK(get(*c, "scan_w") == 0);
    CHECK(get(*c, "dwell_ns") == dwell0);
    CHECK(get(*c, "focus_step") == m.at("focus_step"));
    CHECK(std::filesystem::exists(std::filesystem::path(r->run_dir()) / "frames/focused.tiff"));
  }
}

// The law (alpha 300) used to stop at the first drop of sharpness a whole stride past the peak
// (874 after an 18-step stride, 11 steps past 862.6), where its best frame had 4.9 dB, under the
// 6 dB gate, so the run was refused. It now turns back with half the stride at every drop until
// a drop comes on a one-step stride (VisualServoOptions::refine_to_steps).
TEST_CASE("autofocus with the thesis visual-servo law and an ROI", "[integration][tasks][focus]") {
  SimTasksRig rig({256, 10000, "", {}});
  auto c = rig.client();
  const double truth = rig.world().truth().best_focus_step;
  set(*c, "focus_step", 600);
  client::TaskClient tasks(*c);
  auto r = tasks.run(
      "autofocus", {{"method", std::string("vs")}, {"roi", std::string("64,64,128,128")}}, 60s,
      [](const pb::TaskProgress& p) { std::printf("  vs: %s\n", p.message().c_str()); });
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const double err = r->metrics().at("focus_step") - truth;
  std::printf("autofocus vs: truth %.2f -> %.0f (err %.2f) in %.0f frames\n", truth,
              r->metrics().at("focus_step"), err, r->metrics().at("frames"));
  CHECK(std::abs(err) <= 3.0);
}

// Algorithm 1 as written is its own method: from the range's low end with alpha 400 it takes a
// handful of frames and stops a stride past the peak, or fails at the end of the range with a
// reason (docs/results/focus.md); either way the run says which law ran. A gain given to a law
// that has none is refused.
TEST_CASE("autofocus with the thesis law as written, and alpha only for the servo laws",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256, 10000, "", {}});
  auto c = rig.client();
  const double truth = rig.world().truth().best_focus_step;
  client::TaskClient tasks(*c);
  auto r = tasks.run("autofocus", {{"method", std::string("thesis")}, {"alpha", 400.0}}, 60s);
  REQUIRE(r.ok());
  INFO(why(*r));
  CHECK(r->info().at("method") == "thesis");
  const auto& m = r->metrics();
  REQUIRE(m.count("frames") == 1);
  CHECK(m.at("frames") < 30);  // no compass search: a few strides and a stop
  if (r->state() == pb::TASK_STATE_SUCCEEDED)
    std::printf("autofocus thesis (alpha 400): truth %.2f -> %.0f in %.0f frames\n", truth,
                m.at("focus_step"), m.at("frames"));
  else
    CHECK_THAT(why(*r), Catch::Contains("T2") || Catch::Contains("end of the focus range") ||
                            Catch::Contains("quality gate") || Catch::Contains("no signal"));
  auto bad = tasks.run("autofocus", {{"method", std::string("bracket")}, {"alpha", 300.0}}, 60s);
  REQUIRE(bad.ok());
  CHECK(bad->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(why(*bad), Catch::Contains("alpha") && Catch::Contains("has none"));
}

// A field of noise only: a detector whose noise (500x the default) buries the signal, at contrast
// 0. (Contrast 0 and brightness 100 alone leave 59 % of the pixels showing the specimen.) The run
// fails with the gate's reason and leaves the lens where it found it (it used to stay at the
// last step scanned).
TEST_CASE("autofocus refuses a blank field with the quality gate's reason and restores the focus",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256, 2000, "detector_noise = 10", {}});
  auto c = rig.client();
  set(*c, "contrast", 0);
  set(*c, "focus_step", 700);
  client::TaskClient tasks(*c);
  auto r = tasks.run("autofocus", {}, 30s);
  REQUIRE(r.ok());
  INFO(why(*r));
  CHECK(r->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(why(*r), Catch::Contains("refused"));
  CHECK_THAT(why(*r), Catch::Contains("quality gate") && Catch::Contains("holds no structure"));
  CHECK(get(*c, "scan_w") == 0);
  CHECK(get(*c, "focus_step") == 700);
}

// The simulated SEM as the image server starts it (512 x 512, 360 ns, gold on carbon, 10,000x,
// brightness and contrast 50 %). Autofocus with every default used to fail there: "no signal:
// the best of 15 frames has SNR 1.98 dB, below the floor of 6 dB" (its frames one step from best
// read 2 dB). Now it succeeds, and only after the verification frames bracket the peak.
TEST_CASE("autofocus with the defaults succeeds within 2 steps at the default operating point",
          "[integration][tasks][focus]") {
  SimTasksRig rig({512, 360, "", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  const double truth = rig.world().truth().best_focus_step;
  for (double start : {-1.0, 700.0, 1000.0}) {  // -1: as the image server starts
    if (start > 0) set(*c, "focus_step", start);
    auto r = tasks.run("autofocus", {}, 60s);
    REQUIRE(r.ok());
    INFO("start " << start << ": " << why(*r));
    REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
    const auto& m = r->metrics();
    const double err = m.at("focus_step") - truth;
    std::printf(
        "autofocus defaults: start %.0f truth %.2f -> %.0f (err %.2f steps), %.0f frames, bracket "
        "+-%.0f, %s\n",
        start, truth, m.at("focus_step"), err, m.at("frames"), m.at("bracket_steps"),
        r->info().at("verification").c_str());
    CHECK(std::abs(err) <= 2.0);
    CHECK(m.at("bracket_steps") == 2);
    CHECK(get(*c, "focus_step") == m.at("focus_step"));
  }
}

// A client left the brightness at 25, 90 or 100 %: the detector clips, and the sharpness curve
// bends (clipped frames far from focus score higher than the focused one). Autofocus used to end
// 50-122 steps from the truth there (741, 810, 747 against 862.6; reported as failures only by
// the 6 dB gate, and as successes 40-95 steps off in the soak, whose gate was lower). Now each
// run succeeds within 2 steps or fails with a reason and leaves the focus where it was.
TEST_CASE("autofocus from brightness 25-100 %: success within 2 steps or a failure with a reason",
          "[integration][tasks][focus]") {
  SimTasksRig rig({512, 360, "", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  const double truth = rig.world().truth().best_focus_step;
  int succeeded = 0;
  for (double b : {25.0, 50.0, 75.0, 90.0, 100.0}) {
    set(*c, "brightness", b);
    set(*c, "focus_step", 700);
    auto r = tasks.run("autofocus", {}, 60s);
    REQUIRE(r.ok());
    INFO("brightness " << b << ": " << why(*r));
    const auto& m = r->metrics();
    if (r->state() == pb::TASK_STATE_SUCCEEDED) {
      ++succeeded;
      const double err = m.at("focus_step") - truth;
      std::printf(
          "autofocus brightness %.0f %%: succeeded at %.0f (err %.2f steps, truth %.2f), %.0f "
          "frames\n",
          b, m.at("focus_step"), err, truth, m.at("frames"));
      CHECK(std::abs(err) <= 2.0);
      CHECK(get(*c, "focus_step") == m.at("focus_step"));
    } else {
      std::printf("autofocus brightness %.0f %%: failed after %.0f frames: %s\n", b,
                  m.count("frames") ? m.at("frames") : 0.0, why(*r).c_str());
      CHECK(r->state() == pb::TASK_STATE_FAILED);
      CHECK_THAT(why(*r), Catch::StartsWith("autofocus refused: "));
      CHECK(get(*c, "focus_step") == 700);
    }
    CHECK(get(*c, "brightness") == b);
    CHECK(get(*c, "scan_w") == 0);
    if (b == 50.0) CHECK(r->state() == pb::TASK_STATE_SUCCEEDED);  // the default operating point
  }
  CHECK(succeeded >= 1);
}

TEST_CASE("autofocus cancel stops promptly and restores the scan settings",
          "[integration][tasks][focus]") {
  SimTasksRig rig({});
  auto c = rig.client();
  set(*c, "focus_step", 600);
  client::TaskClient tasks(*c);
  check_cancels_promptly(tasks, "autofocus", {{"method", std::string("search")}}, 20ms);
  CHECK(get(*c, "scan_w") == 0);
}

TEST_CASE("while autofocus runs, other clients' parameter changes are refused naming the run",
          "[integration][tasks][focus]") {
  SimTasksRig rig({});
  auto c = rig.client();
  auto other = rig.client();
  set(*c, "focus_step", 600);
  const double brightness = get(*other, "brightness");
  client::TaskClient tasks(*c);
  auto started = tasks.start("autofocus", {{"method", std::string("search")}});  // over 100 frames
  REQUIRE(started.ok());
  auto refused = other->set_param("brightness", brightness + 10);
  REQUIRE_FALSE(refused.ok());
  INFO(refused.error().message());
  CHECK(refused.error().code == make_error_code(core::Errc::busy));
  CHECK_THAT(refused.error().message(), Catch::Contains("set brightness refused") &&
                                            Catch::Contains(started->run_id()) &&
                                            Catch::Contains("(autofocus)"));
  CHECK(get(*other, "brightness") == brightness);  // reads still pass, and nothing changed
  REQUIRE_FALSE(tasks.cancel(started->run_id()));
  auto r = tasks.wait(started->run_id(), 10s);
  REQUIRE(r.ok());
  CHECK(r->state() == pb::TASK_STATE_CANCELLED);
  set(*other, "brightness", brightness + 10);  // the hold ends with the run
  CHECK(get(*other, "brightness") == brightness + 10);
}

// The threshold regions are one of each polarity (gripper and part); two bright regions were the
// gripper's two fingers, at one height.
TEST_CASE("depth: inter-object depth of gripper and part within half a depth of focus",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256, 10000, "specimen = \"gripper_over_parts\"\ndrift = \"none\"", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = tasks.run("depth", {}, 60s);
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const auto& m = r->metrics();
  const cv::Mat h = rig.world().true_height_map_um();
  double z[2];
  for (int k = 0; k < 2; ++k) {
    const std::string p = "region" + std::to_string(k + 1) + "_";
    cv::Rect box(int(m.at(p + "x")), int(m.at(p + "y")), int(m.at(p + "w")), int(m.at(p + "h")));
    cv::Mat roi = h(box).clone().reshape(1, 1);
    cv::sort(roi, roi, cv::SORT_ASCENDING);
    z[k] = roi.at<float>(0, roi.cols / 2);
  }
  const double truth = std::abs(z[0] - z[1]);
  const double dof = rig.world().truth().depth_of_focus_um;
  std::printf(
      "depth: Z_io %.1f +- %.1f um, truth %.1f um (error %.1f um, DoF %.1f um), %.0f frames\n",
      m.at("z_io_um"), m.at("z_io_uncertainty_um"), truth, m.at("z_io_um") - truth, dof,
      m.at("frames"));
  CHECK(truth > 2 * dof);  // two objects at different heights really were found
  // The gripper box reaches over its outline: 6-52 um in three runs (60-128 um with the
  // inscribed box alone).
  CHECK(std::abs(m.at("z_io_um") - truth) <= 0.5 * dof);
  CHECK(m.at("z_io_uncertainty_um") > 0);
}

// The stack must span the scene: the stage at WD 10 mm and the gripper 3 mm above it (WD 7 mm),
// 300 um a step, with the aperture opened to 100 um as in the thesis. (A 150 um range centred on
// the prefocused field held only one of the two heights.) Heights are compared as focal WDs
// against the truth, with no offset removed. Returns the RMS in WD steps.
double shape_from_focus_rms_steps(const SimRigOptions& options) {
  SimTasksRig rig(options);
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = tasks.run("shape-from-focus",
                     {{"wd_min_mm", 6.7},
                      {"wd_max_mm", 10.3},
                      {"images", std::int64_t{13}},
                      {"aperture_um", 100.0}},
                     90s);
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const std::filesystem::path dir = r->run_dir();
  for (const char* f : {"height_um.tiff", "height.ply", "height.png", "all_in_focus.png"}) {
    INFO(f);
    CHECK(std::filesystem::exists(dir / f));
  }
  auto height = io::read_image((dir / "height_um.tiff").string());
  REQUIRE(height.ok());
  REQUIRE(height->type() == CV_32FC1);
  const cv::Mat truth = rig.world().true_height_map_um();
  REQUIRE(truth.size() == height->size());
  double t_lo, t_hi;
  cv::minMaxLoc(truth, &t_lo, &t_hi);
  const auto& m = r->metrics();
  // The stack covers every true height (focal WD = specimen WD - height).
  const double spec_wd_um = rig.world().config().specimen_wd_mm * 1000;
  CHECK(m.at("wd_min_mm") * 1000 <= spec_wd_um - t_hi);
  CHECK(m.at("wd_max_mm") * 1000 >= spec_wd_um - t_lo);
  CHECK(m.at("images") == 13);
  // Heights are measured from the plane focused at the largest WD of the stack.
  const double wd_max_um = m.at("wd_max_mm") * 1000;
  cv::Mat est_wd = wd_max_um - *height;
  cv::Mat true_wd = spec_wd_um - truth;
  cv::Mat diff = est_wd - true_wd;
  const double rms = std::sqrt(cv::mean(diff.mul(diff))[0]);
  const double step = m.at("wd_step_um");
  std::printf(
      "shape-from-focus %dx%d at %.0f ns: %.0f images, WD step %.1f um, valid %.2f, height RMS vs "
      "truth %.2f um (%.2f steps)\n",
      options.size_px, options.size_px, options.dwell_ns, m.at("images"), step,
      m.at("valid_fraction"), rms, rms / step);
  return rms / step;
}

// The thesis' operating point (512 x 512, 360 ns, 300x): about 0 dB, so the measure is averaged.
// The default quality gate passes these frames (they hold structure); its old 6 dB floor refused
// them and this case configured it down to -10 dB.
TEST_CASE(
    "shape-from-focus writes the height map, PLY and PNG with a height RMS vs truth within one WD "
    "step",
    "[integration][tasks][focus]") {
  const double rms_steps = shape_from_focus_rms_steps(
      {512, 360, "specimen = \"gripper_over_parts\"\ndrift = \"none\"", {{"magnification", 300}}});
  // Five runs: 0.79-0.85 steps (236-254 um; the frames' noise differs from run to run) with the
  // task's per-region mode threshold (1.5 steps, regions from Otsu on the all-in-focus image);
  // 0.94-1.00 without it, when this limit was 1.1.
  CHECK(rms_steps <= 0.95);
}

// A slow scan (256 x 256, 10 us). Per pixel the 3 x 3 measure here still peaked on noise on the
// plain stage, and the stage pixels a few px from the fingers took the fingers' height: 2.06 WD
// steps RMS (617 um). The measure is now always averaged (15 x 15, edge-aware) and the pixels
// near a height step take the height of the neighbours whose brightness through the stack they
// share, which puts the fingers' edges back: eight runs 233-245 um (0.78-0.82 step); with the
// per-region mode threshold five runs 244-248 um (0.81-0.83).
TEST_CASE("shape-from-focus height RMS within one WD step at a slow scan",
          "[integration][tasks][focus]") {
  const double rms_steps =
      shape_from_focus_rms_steps({256,
                                  10000,
                                  "specimen = \"gripper_over_parts\"\ndrift = \"none\"",
                                  {{"magnification", 300}}});
  CHECK(rms_steps <= 0.95);
}

// No aperture given: the task takes it from eq. 4.2 for the 300 um step. At 256 px no aperture
// brings the depth of focus under 0.4 step (240 um at 100 um), so it takes the largest.
TEST_CASE("shape-from-focus chooses the aperture for the depth step",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256,
                   10000,
                   "specimen = \"gripper_over_parts\"\ndrift = \"none\"",
                   {{"magnification", 300}}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = tasks.run("shape-from-focus",
                     {{"wd_min_mm", 6.7}, {"wd_max_mm", 10.3}, {"images", std::int64_t{13}}}, 90s);
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const auto& m = r->metrics();
  CHECK(m.at("aperture_um") == 100);
  CHECK(m.at("dof_um") > 0.4 * m.at("wd_step_um"));
  CHECK(get(*c, "aperture_um") == 100);
}

// A field of noise only, as above.
TEST_CASE("depth and shape-from-focus refuse a blank field with the quality gate's reason",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256, 2000, "detector_noise = 10", {}});
  auto c = rig.client();
  set(*c, "contrast", 0);
  client::TaskClient tasks(*c);
  for (const char* task : {"depth", "shape-from-focus"}) {
    auto r = tasks.run(task, {}, 60s);
    REQUIRE(r.ok());
    INFO(task << ": " << why(*r));
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(why(*r), Catch::Contains("refused"));
    CHECK_THAT(why(*r), Catch::Contains("quality gate") || Catch::Contains("SNR"));
    CHECK(get(*c, "scan_w") == 0);
  }
  // Without prefocus, shape from focus checks the first frame itself.
  const double wd0 = get(*c, "wd_mm");
  auto r = tasks.run("shape-from-focus", {{"prefocus", false}}, 60s);
  REQUIRE(r.ok());
  INFO(why(*r));
  CHECK(r->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(why(*r), Catch::StartsWith("shape-from-focus refused"));
  CHECK(std::abs(get(*c, "wd_mm") - wd0) < 1e-6);  // the stack was never started
}

TEST_CASE("depth and shape-from-focus refuse impossible parameters with a reason",
          "[integration][tasks][focus]") {
  SimTasksRig rig({256, 10000, "specimen = \"gripper_over_parts\"\ndrift = \"none\"", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  struct Case {
    const char* task;
    client::TaskParams params;
    const char* reason;
  };
  const std::vector<Case> cases = {
      {"shape-from-focus", {{"wd_min_mm", 10.2}, {"wd_max_mm", 9.8}}, "must exceed wd_min_mm"},
      {"shape-from-focus",
       {{"wd_min_mm", 9.8}, {"wd_max_mm", 10.2}, {"images", std::int64_t{2}}},
       "at least 3 images"},
      {"shape-from-focus",
       {{"wd_min_mm", 9.8}, {"wd_max_mm", 10.2}, {"images", std::int64_t{1}}},
       "at least 3 images"},
      {"depth",
       {{"rois", std::string("user")},
        {"user_rois", std::string("0,0,64,64;240,240,64,64")},
        {"prefocus", false}},
       "lies outside the 256x256 frame"},
      {"depth",
       {{"rois", std::string("user")}, {"user_rois", std::string("0,0,64")}, {"prefocus", false}},
       "user_rois"},
      {"depth",
       {{"rois", std::string("user")},
        {"user_rois", std::string("0,0,64,64")},
        {"prefocus", false}},
       "two regions"},
  };
  for (const Case& k : cases) {
    auto r = tasks.run(k.task, k.params, 60s);
    REQUIRE(r.ok());
    INFO(k.task << ": " << why(*r));
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(why(*r), Catch::Contains(k.reason));
    CHECK(r->metrics().count("frames") ==
          0);  // refused before a region was focused or a stack taken
  }
  // A parameter outside its declared range never starts the task.
  auto r = tasks.run("shape-from-focus", {{"aperture_um", 1000.0}}, 60s);
  if (r.ok()) {
    INFO(why(*r));
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(why(*r), Catch::Contains("aperture_um"));
  } else {
    CHECK_THAT(r.error().message(), Catch::Contains("aperture_um"));
  }
}

// The detector drifting during the run (a fault-plan ramp of the brightness, 1 % and 5 % per
// second of simulated time, which no client's set could do while the run holds the imaging
// parameters): success within 2 steps, or a failure that says why; never a success far off.
// Measured: at 1 %/s 862-863 (the run spans 10-14 s); at 5 %/s refused, the result (816-823)
// holding no structure with 42-84 % of the pixels clipped white.
TEST_CASE(
    "autofocus while the brightness drifts: success within 2 steps or a failure with a reason",
    "[integration][tasks][focus]") {
  for (int duration_s : {100, 20}) {
    SimTasksRig rig({512,
                     360,
                     fmt::format("[[sim.faults.ramp]]\nparam = \"brightness\"\nstart_s = "
                                 "0\nduration_s = {}\ndelta = 100",
                                 duration_s),
                     {}});
    auto c = rig.client();
    client::TaskClient tasks(*c);
    const double truth = rig.world().truth().best_focus_step;
    set(*c, "focus_step", 700);
    auto r = tasks.run("autofocus", {}, 60s);
    REQUIRE(r.ok());
    INFO(duration_s << " s ramp: " << why(*r));
    const auto& m = r->metrics();
    std::printf(
        "autofocus under a brightness ramp of %.0f %%/s: %s, focus %.0f (truth %.2f), %.0f frames, "
        "%s\n",
        100.0 / duration_s, r->state() == pb::TASK_STATE_SUCCEEDED ? "succeeded" : "failed",
        m.at("focus_step"), truth, m.at("frames"), why(*r).c_str());
    if (r->state() == pb::TASK_STATE_SUCCEEDED) {
      CHECK(std::abs(m.at("focus_step") - truth) <= 2.0);
    } else {
      CHECK_THAT(why(*r), Catch::StartsWith("autofocus refused: "));
      CHECK(get(*c, "focus_step") == 700);
    }
  }
}

// What `semservo sim truth --height-map` writes: the world's true height map, sent through both
// daemons, for scoring a shape-from-focus height map over the wire.
TEST_CASE("the truth query serves the true height map of the current scan through both daemons",
          "[integration][tasks][focus]") {
  SimTasksRig rig(
      {96, 2000, "specimen = \"gripper_over_parts\"\ndrift = \"none\"", {{"magnification", 300}}});
  auto c = rig.client();
  set(*c, "height", 64);  // not square: rows and columns must not be swapped
  REQUIRE(c->grab(true, 5000ms).ok());
  v1::TruthRequest q;
  q.set_height_map(true);
  auto r = c->truth(q);
  REQUIRE(r.ok());
  REQUIRE(r->height_map_width() == 96);
  REQUIRE(r->height_map_height() == 64);
  REQUIRE(r->height_map_um().size() == 96 * 64 * sizeof(float));
  cv::Mat wire(64, 96, CV_32F, const_cast<char*>(r->height_map_um().data()));
  const cv::Mat truth = rig.world().true_height_map_um();
  REQUIRE(truth.size() == wire.size());
  CHECK(cv::norm(wire, truth, cv::NORM_INF) == 0.0);
  double lo, hi;
  cv::minMaxLoc(truth, &lo, &hi);
  CHECK(hi - lo > 1000);  // the gripper (3 mm above the parts) is in the field
  // Without the flag no map is sent.
  auto plain = c->truth(v1::TruthRequest{});
  REQUIRE(plain.ok());
  CHECK(plain->height_map_um().empty());
}
