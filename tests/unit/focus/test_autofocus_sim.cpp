// Autofocus, depth from focus and shape from focus against the simulated SEM's ground truth.
#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include <catch2/catch.hpp>

#include "focus_rig.hpp"
#include "semservo/control/autofocus.hpp"
#include "semservo/vision/depth_from_focus.hpp"
#include "semservo/vision/focus_stack.hpp"

using namespace semservo;
using control::AutofocusStatus;

namespace {

control::AutofocusCommonOptions common_for(const sim::World& w) {
  control::AutofocusCommonOptions c;
  const core::FocusCurve* curve = &w.focus_curve();
  c.wd_mm_of_step = [curve](double f) { return curve->wd_mm(f); };
  c.snr_floor_db = -12;  // the simulator's frames at 360 ns read -8..+5 dB near focus
  return c;
}

void set(sim::World& w, const char* name, double v) {
  const auto st = w.set_param(name, v);
  INFO(name << " = " << v << ": " << st.message());
  REQUIRE_FALSE(st);
}

int median(std::vector<int> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

std::string dump(const control::AutofocusLaw& law) {
  std::string out;
  for (const auto& h : law.history())
    out += std::to_string(h.focus_step) + ":" + std::to_string(h.sharpness) + " ";
  return out;
}

}  // namespace

TEST_CASE("bracket fit reaches the true best focus within one step from any start, <= 15 frames",
          "[unit][focus][sim]") {
  std::vector<int> frames;
  for (double mag : {300.0, 1000.0}) {
    for (int start : {573, 760, 1000, 1218}) {
      auto w = experiments::make_world("chessboard", mag, static_cast<std::uint64_t>(start));
      set(*w, "focus_step", start);
      experiments::FocusRig rig(w);
      control::BracketFitAutofocus law(common_for(*w));
      const auto run = rig.run(law);
      const double truth = w->truth().best_focus_step;
      INFO(mag << "x from " << start << ": " << run.result.focus_step << " vs " << truth << " in "
               << run.result.frames << " frames: " << run.result.reason << "\n"
               << dump(law));
      REQUIRE(run.result.status == AutofocusStatus::converged);
      CHECK(std::abs(run.result.focus_step - truth) <= 1.0);
      CHECK(run.result.confidence > 0.5);
      CHECK(run.result.wd_mm == Approx(w->focus_curve().wd_mm(run.result.focus_step)));
      frames.push_back(run.result.frames);
    }
  }
  CHECK(median(frames) <= 15);
}

TEST_CASE("thesis law uses fewer frames than the search baseline on the simulator",
          "[unit][focus][sim]") {
  for (double mag : {300.0, 1000.0}) {
    auto w = experiments::make_world("chessboard", mag, 3);
    experiments::FocusRig rig(w);
    control::VisualServoAutofocus servo(common_for(*w));
    control::SearchAutofocus search(common_for(*w));
    const auto rs = rig.run(servo);
    const auto rb = rig.run(search);
    const double truth = w->truth().best_focus_step;
    INFO(mag << "x: servo " << rs.result.focus_step << " in " << rs.result.frames << " ("
             << rs.result.reason << "), search " << rb.result.focus_step << " in "
             << rb.result.frames << ", truth " << truth);
    REQUIRE(rs.result.status == AutofocusStatus::converged);
    REQUIRE(rb.result.status == AutofocusStatus::converged);
    CHECK(rs.result.frames < rb.result.frames);
    CHECK(rs.sim_s < rb.sim_s);
    CHECK(std::abs(rb.result.focus_step - truth) <= 1.0);
  }
}

// Thesis tables 4.4-4.6 conditions at every magnification of the tables, against the
// simulator's true best focus. The charged SiO2 curve drifts up from frame to frame as the
// charge builds and, charged, dips at focus between two maxima; the centre of symmetry of
// time-balanced pairs finds it. A run whose closest pairs leave the centre uncertain scans up
// to two pairs more (15 frames, at most 19).
TEST_CASE("bracket fit is robust to brightness, fast scan and charging", "[unit][focus][sim]") {
  struct Case {
    const char* name;
    const char* specimen;
    double dwell_ns, brightness;
  };
  std::vector<int> frames;
  for (const Case& c : {Case{"increased brightness", "chessboard", 360, 70},
                        Case{"fast scan", "chessboard", 180, 50},
                        Case{"charging SiO2", "sio2_charging", 360, 50}}) {
    for (double mag : {300.0, 500.0, 800.0, 1000.0}) {
      auto w = experiments::make_world(c.specimen, mag, 11, c.dwell_ns);
      set(*w, "brightness", c.brightness);
      experiments::FocusRig rig(w);
      control::BracketFitAutofocus law(common_for(*w));
      const auto run = rig.run(law);
      const double truth = w->truth().best_focus_step;
      INFO(c.name << " at " << mag << "x: " << run.result.focus_step << " vs " << truth << " in "
                  << run.result.frames << ": " << run.result.reason << "\n"
                  << dump(law));
      REQUIRE(run.result.status == AutofocusStatus::converged);
      CHECK(std::abs(run.result.focus_step - truth) <= 1.0);
      CHECK(run.result.frames <= 19);
      frames.push_back(run.result.frames);
    }
  }
  CHECK(median(frames) <= 15);
}

TEST_CASE("every law refuses a field without signal", "[unit][focus][sim]") {
  for (auto method :
       {control::AutofocusMethod::bracket_fit, control::AutofocusMethod::visual_servo}) {
    sim::WorldConfig cfg;
    cfg.specimen = "chessboard";
    cfg.drift = "none";
    cfg.collection_efficiency = 0.001;  // detector blind: the frames are noise only
    auto w = std::make_shared<sim::World>(cfg);
    set(*w, "width", 512);
    set(*w, "height", 512);
    set(*w, "magnification", 300);
    set(*w, "probe_current_pa", 1);
    experiments::FocusRig rig(w);
    auto law = control::make_autofocus_law(method, common_for(*w));
    const auto run = rig.run(*law);
    INFO(control::to_string(method) << ": " << run.result.reason);
    CHECK(run.result.status == AutofocusStatus::failed);
    CHECK((run.result.reason.find("no signal") != std::string::npos ||
           run.result.reason.find("no sharpness peak") != std::string::npos));
  }
}

// Goal: the inter-object depth within one depth of focus of the truth (43 um against a 193 um depth
// of focus on this scene and seed when last measured).
// The gripper's box reaches over its outline (vision::outline_box): inside the plain jaw the
// focus curve is mostly noise (Z_io 8-217 um off over six seeds with the inscribed box, 8-57 um
// with the outline; docs/results/focus.md).
TEST_CASE("inter-object depth of gripper and part within half a depth of focus",
          "[unit][focus][sim]") {
  auto w = experiments::make_world("gripper_over_parts", 300, 5);
  experiments::FocusRig rig(w);
  // A sharp view of the gripper for the segmentation (the thesis focuses globally first).
  const core::FocusCurve& fc = w->focus_curve();
  rig.probe(static_cast<int>(std::lround(fc.step_for_wd(7.0))), control::ScanMode::normal);
  const cv::Mat view = rig.last_image().clone();
  const auto objects = vision::rois_from_threshold(view, -1, false, 2000);
  const auto background = vision::rois_from_threshold(view, -1, true, 2000);
  REQUIRE_FALSE(objects.empty());
  REQUIRE_FALSE(background.empty());
  const cv::Rect grip_inside = vision::inscribed_box(objects.front().mask);
  const cv::Rect grip = vision::outline_box(objects.front().mask);
  const cv::Rect part = vision::inscribed_box(background.front().mask);
  REQUIRE(grip.area() > 500);
  CHECK(grip.width == grip_inside.width + 8);  // 4 px each side at 512 px
  REQUIRE(part.area() > 500);
  auto focus_roi = [&](const cv::Rect& roi) {
    experiments::FocusRigOptions o;
    o.roi = roi;
    o.search_area_px = 0;  // the ROI may lie anywhere in the field
    experiments::FocusRig r(w, o);
    control::BracketFitAutofocus law(common_for(*w));
    const auto run = r.run(law);
    INFO("roi " << roi << ": " << run.result.reason);
    REQUIRE(run.result.status == AutofocusStatus::converged);
    return run.result;
  };
  const auto rg = focus_roi(grip), rp = focus_roi(part);
  const double truth_grip = w->best_focus_step_for_region(grip_inside),
               truth_part = w->best_focus_step_for_region(part);
  const double dof_um = w->truth().depth_of_focus_um;
  const auto est = vision::inter_object_depth(rp.wd_mm, rg.wd_mm, dof_um, dof_um);
  const double truth_um = std::abs(fc.wd_mm(truth_part) - fc.wd_mm(truth_grip)) * 1000;
  INFO("Z_io " << est.z_io_um << " +- " << est.uncertainty_um << " um, truth " << truth_um
               << " um, DOF " << dof_um << " um; steps " << rg.focus_step << "/" << truth_grip
               << ", " << rp.focus_step << "/" << truth_part);
  CHECK(std::abs(est.z_io_um - truth_um) <= 0.5 * dof_um);
  CHECK(truth_um > 2000);  // the scene does hold two objects 3 mm apart
}

// One WD step RMS over the whole field. The per-pixel measure is noise-dominated (0 dB), so it is
// averaged over 15 x 15, but edge-aware (guided by each pixel's brightness through the stack):
// a plain box let the fingers' sharp edges win 8 px into the stage around them (345 um RMS,
// 61 % of the squared error in that band). What remains of that bleed (2 px) was eroded; now the
// pixels near a height step take the height of the neighbours whose brightness through the stack
// they share (253 um, 282 um where valid), and the surface fit keeps the 3 mm cliffs (robust
// second-difference penalty) instead of smearing them.
// Seeds 9, 1, 2, 3, 21, 42 with the erosion: 254, 278, 284, 270, 278, 270 um with a 300 um step.
TEST_CASE("shape from focus of the gripper scene within one WD step RMS",
          "[unit][focus][sim][slow]") {
  auto w = experiments::make_world("gripper_over_parts", 300, 9);
  set(*w, "aperture_um", 100);  // the thesis opens the aperture to shrink the depth of focus
  const core::FocusCurve& fc = w->focus_curve();
  experiments::FocusRig rig(w);
  const double step_um = 300;  // focus steps are about 46 um apart: no WD repeats
  const auto stack = experiments::take_wd_stack(rig, fc, 10300, 6700, step_um);
  const auto res = vision::shape_from_focus(stack.images, stack.wd_um);
  const auto err = experiments::shape_error(*w, res, stack.wd_um);
  const double rms_all = err.rms_all_um, rms_valid = err.rms_valid_um;
  INFO("RMS " << rms_all << " um over the field, " << rms_valid << " um where the focus measure "
              << "was valid (" << 100 * res.valid_fraction << " %), WD step " << step_um << " um");
  CHECK(rms_valid <= 1.2 * step_um);
  CHECK(rms_all <= step_um);
}
