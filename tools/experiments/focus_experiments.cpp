// Focus experiments on the simulated SEM (thesis chapter 4): figure 4.6 (sharpness vs focus
// step at 300x and 1000x), tables 4.3-4.6 (thesis law vs search vs bracket fit: time, frames,
// step error at 300/500/800/1000x under four conditions), table 4.7 (time vs alpha), figures
// 4.19-4.21 (inter-object depth of gripper and part) and 4.26-4.31 (shape from focus), with
// the simulator's truth beside each. Writes docs/results/focus.md and PNGs.
// Usage: focus_experiments --out DIR [--quick] [--only SECTION] [--seeds N]
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "focus_rig.hpp"
#include "semservo/control/autofocus.hpp"
#include "semservo/io/plot.hpp"
#include "semservo/vision/depth_from_focus.hpp"
#include "semservo/vision/focus_stack.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

control::AutofocusCommonOptions common_for(const sim::World& w) {
  control::AutofocusCommonOptions c;
  const core::FocusCurve* curve = &w.focus_curve();
  c.wd_mm_of_step = [curve](double f) { return curve->wd_mm(f); };
  c.snr_floor_db = -12;
  return c;
}

void set(sim::World& w, const char* name, double v) {
  if (auto st = w.set_param(name, v))
    throw std::runtime_error(std::string("set ") + name + ": " + st.message());
}

std::string fmt(const char* f, double v) {
  char b[64];
  std::snprintf(b, sizeof b, f, v);
  return b;
}

/// Writes DIR/NAME as a line plot.
void plot_png(const std::string& out, const std::string& name,
              const std::vector<io::PlotSeries>& series, const std::string& title,
              const std::string& x_label, const std::string& y_label) {
  io::PlotOptions spec;
  spec.title = title;
  spec.x_label = x_label;
  spec.y_label = y_label;
  io::write_plot_png(out + "/" + name, series, spec);
}

struct Condition {
  std::string name, specimen;
  double dwell_ns, brightness;
};

// ---------------------------------------------------------------------------------------------
void figure_4_6(const std::string& out, std::ostream& md, bool quick) {
  md << "## Figure 4.6: sharpness (normalised variance) vs focus step\n\n"
     << "Chessboard specimen at WD 10 mm, 512 x 512, 360 ns; every " << (quick ? 10 : 5)
     << " steps over the monotonic part of the focus curve. The vertical position of the peak "
        "is the simulator's best focus step (truth, field centre).\n\n";
  std::vector<io::PlotSeries> series;
  md << "| magnification | truth best step | sharpest sampled step | peak NV | NV 150 steps below "
        "|\n|---|---|---|---|---|\n";
  int k = 0;
  for (double mag : {300.0, 1000.0}) {
    auto w = experiments::make_world("chessboard", mag, 1);
    experiments::FocusRig rig(w);
    io::PlotSeries s;
    s.label = fmt("%.0fx", mag);
    s.colour = io::plot_palette()[k++];
    s.markers = false;
    for (int f = 573; f <= 1218; f += quick ? 10 : 5) {
      s.x.push_back(f);
      s.y.push_back(rig.probe(f, control::ScanMode::normal).sharpness);
    }
    const auto it = std::max_element(s.y.begin(), s.y.end());
    const double truth = w->truth().best_focus_step;
    const auto below = std::min_element(s.x.begin(), s.x.end(), [&](double a, double b) {
      return std::abs(a - (truth - 150)) < std::abs(b - (truth - 150));
    });
    md << "| " << mag << "x | " << fmt("%.2f", truth) << " | " << s.x[it - s.y.begin()] << " | "
       << fmt("%.2f", *it) << " | " << fmt("%.2f", s.y[below - s.x.begin()]) << " |\n";
    series.push_back(s);
  }
  plot_png(out, "focus_fig4_6.png", series,
           "Figure 4.6: normalised variance vs focus step (simulator)", "focus step",
           "normalised variance");
  md << "\n![figure 4.6](focus_fig4_6.png)\n\n";
}

// ---------------------------------------------------------------------------------------------
struct MethodRun {
  experiments::FocusRig::Run run;
  double truth = 0;
};

MethodRun run_method(control::AutofocusMethod m, const Condition& c, double mag, std::uint64_t seed,
                     double alpha = 300,
                     std::vector<control::VisualServoAutofocus::Trace>* trace = nullptr) {
  auto w = experiments::make_world(c.specimen, mag, seed, c.dwell_ns);
  set(*w, "brightness", c.brightness);
  experiments::FocusRig rig(w);
  MethodRun out;
  if (m == control::AutofocusMethod::visual_servo) {
    control::VisualServoOptions o;
    o.alpha = alpha;
    control::VisualServoAutofocus law(common_for(*w), o);
    out.run = rig.run(law);
    if (trace) *trace = law.trace();
  } else if (m == control::AutofocusMethod::thesis_servo) {
    control::ThesisServoOptions o;
    o.alpha = alpha;
    control::ThesisServoAutofocus law(common_for(*w), o);
    out.run = rig.run(law);
    if (trace) *trace = law.trace();
  } else {
    auto law = control::make_autofocus_law(m, common_for(*w));
    out.run = rig.run(*law);
  }
  out.truth = w->truth().best_focus_step;
  return out;
}

void tables_4_3_to_4_6(const std::string& out, std::ostream& md, bool quick) {
  const std::vector<Condition> conditions = {
      {"Table 4.3: optimal conditions (chessboard, 360 ns, brightness 50 %)", "chessboard", 360,
       50},
      {"Table 4.4: increased brightness (70 %)", "chessboard", 360, 70},
      {"Table 4.5: fast scan (180 ns dwell, more noise)", "chessboard", 180, 50},
      {"Table 4.6: charging silicon dioxide sample", "sio2_charging", 360, 50},
  };
  const std::vector<double> mags =
      quick ? std::vector<double>{300, 1000} : std::vector<double>{300, 500, 800, 1000};
  md << "## Tables 4.3-4.6: thesis law as written and refined vs search baseline vs bracket "
        "fit\n\n"
     << "Time is simulated SEM time (scan time of every frame, eq. 2.2, plus nothing else: the "
        "image transfer of the thesis is not modelled); frames are frames scanned. Step error is "
        "against the simulator's true best focus step (the thesis could only compare with its "
        "search result). Both thesis laws: alpha = 300, start at step 573 (the far end of the "
        "focus curve, as the thesis' F = 10 is), stop limit -0.001; as written: algorithm 1 with "
        "nothing added (method thesis_servo); refined: with a direction deadband, a minimum gain "
        "before stopping, a stride clamp and a compass search after the stop (visual_servo). "
        "Search: passes at 50, 20, 1 steps on "
        "four sub-regions. Bracket fit: 6 coarse search-mode frames (256 x 256 centre, half dwell) "
        "then a normal-mode triple and symmetric pairs at 12, 5 and 2 steps (two more pairs when "
        "the centre stays uncertain).\n\n";
  int total = 0, within1 = 0;
  std::vector<int> fit_frames;
  for (const auto& c : conditions) {
    md << "### " << c.name << "\n\n"
       << "| mag | truth step | thesis law as written: step / err / frames / time s | thesis law "
          "refined: step / err / frames / time s | search: step / err / frames / time s | "
          "bracket fit: step / err / frames / time s / confidence |\n|---|---|---|---|---|---|\n";
    for (double mag : mags) {
      const std::uint64_t seed = static_cast<std::uint64_t>(mag) + 7;
      md << "| " << mag << "x ";
      bool first = true;
      for (auto m : {control::AutofocusMethod::thesis_servo, control::AutofocusMethod::visual_servo,
                     control::AutofocusMethod::search, control::AutofocusMethod::bracket_fit}) {
        const auto r = run_method(m, c, mag, seed);
        if (first) md << "| " << fmt("%.2f", r.truth) << " ";
        first = false;
        const auto& res = r.run.result;
        if (res.status != control::AutofocusStatus::converged) {
          md << "| " << control::to_string(res.status) << " (" << res.frames
             << " frames): " << res.reason << " ";
          continue;
        }
        md << "| " << res.focus_step << " / " << fmt("%+.2f", res.focus_step - r.truth) << " / "
           << res.frames << " / " << fmt("%.1f", r.run.sim_s);
        if (m == control::AutofocusMethod::bracket_fit) {
          md << " / " << fmt("%.2f", res.confidence);
          ++total;
          within1 += std::abs(res.focus_step - r.truth) <= 1.0;
          fit_frames.push_back(res.frames);
        }
        md << " ";
      }
      md << "|\n";
      std::fflush(stdout);
    }
    md << "\n";
  }
  std::sort(fit_frames.begin(), fit_frames.end());
  md << "Bracket fit over all conditions: " << within1 << " of " << total
     << " runs within 1 step of the truth; median "
     << (fit_frames.empty() ? 0 : fit_frames[fit_frames.size() / 2]) << " frames (max "
     << (fit_frames.empty() ? 0 : fit_frames.back()) << ").\n\n";
  (void)out;
}

// Accuracy of the bracket fit over many seeds: the four conditions of tables 4.3-4.6 at 300,
// 500, 800 and 1000x, seeds mag + 7 + 1000 k (k = 0 is the seed of the tables above).
void seed_sweep(std::ostream& md, int seeds) {
  const std::vector<Condition> conditions = {
      {"optimal", "chessboard", 360, 50},
      {"brightness 70 %", "chessboard", 360, 70},
      {"fast scan 180 ns", "chessboard", 180, 50},
      {"charging SiO2", "sio2_charging", 360, 50},
  };
  md << "## Bracket fit over " << seeds << " seeds per cell\n\n"
     << "Seeds mag + 7 + 1000 k, k = 0.." << seeds - 1
     << " (k = 0: the tables above). Within 1: runs with "
        "|focus step - truth| <= 1; frames: median and maximum.\n\n"
     << "| condition | mag | within 1 step | median frames | max frames | max abs error, steps "
        "|\n|---|---|---|---|---|---|\n";
  int total = 0, within1 = 0;
  std::vector<int> all_frames;
  for (const auto& c : conditions) {
    for (double mag : {300.0, 500.0, 800.0, 1000.0}) {
      int ok = 0;
      double worst = 0;
      std::vector<int> frames;
      for (int k = 0; k < seeds; ++k) {
        const auto seed =
            static_cast<std::uint64_t>(mag) + 7 + 1000 * static_cast<std::uint64_t>(k);
        const auto r = run_method(control::AutofocusMethod::bracket_fit, c, mag, seed);
        const double err = r.run.result.status == control::AutofocusStatus::converged
                               ? std::abs(r.run.result.focus_step - r.truth)
                               : std::numeric_limits<double>::infinity();
        ok += err <= 1.0;
        worst = std::max(worst, err);
        frames.push_back(r.run.result.frames);
        all_frames.push_back(r.run.result.frames);
      }
      std::sort(frames.begin(), frames.end());
      total += seeds;
      within1 += ok;
      md << "| " << c.name << " | " << mag << "x | " << ok << " / " << seeds << " | "
         << frames[frames.size() / 2] << " | " << frames.back() << " | " << fmt("%.2f", worst)
         << " |\n";
      md.flush();
    }
  }
  std::sort(all_frames.begin(), all_frames.end());
  const auto at15 = std::count(all_frames.begin(), all_frames.end(), 15);
  md << "\nOver all " << total << " runs: " << within1 << " within 1 step; median "
     << all_frames[all_frames.size() / 2] << " frames, " << at15 << " runs at 15, max "
     << all_frames.back() << ".\n\n";
}

void write_trace_png(const std::string& path, const std::string& title,
                     const std::vector<control::VisualServoAutofocus::Trace>& trace) {
  // Figures 4.10-4.11: sharpness, gain and T2 per iteration.
  io::PlotSeries s, g, t2;
  s.markers = g.markers = t2.markers = true;
  for (std::size_t i = 0; i < trace.size(); ++i) {
    s.x.push_back(static_cast<double>(i));
    s.y.push_back(trace[i].sharpness);
    g.x.push_back(static_cast<double>(i));
    g.y.push_back(trace[i].lambda / 10.0);
    t2.x.push_back(static_cast<double>(i));
    t2.y.push_back(trace[i].t2);
  }
  s.label = "sharpness (NV)";
  g.label = "gain lambda / 10";
  g.colour = io::plot_palette()[1];
  t2.label = "secondary task T2";
  t2.colour = io::plot_palette()[2];
  io::PlotOptions spec;
  spec.title = title;
  spec.x_label = "iteration";
  spec.y_label = "value";
  io::write_plot_png(path, {s, g, t2}, spec);
}

// Time vs alpha for both servo laws, over `seeds` seeds (21 + 1000 k) per cell: median
// simulated time and frames, and how many runs ended within one step of the truth.
void table_4_7(const std::string& out, std::ostream& md, bool quick, int seeds) {
  md << "## Table 4.7: thesis laws, time (simulated s) and frames vs alpha\n\n"
     << "Chessboard, optimal conditions, start at step 573; per cell " << seeds
     << " seeds (21 + 1000 k): median simulated time, median frames, runs within 1 step of the "
        "truth, runs stopped at one of the first two frames.\n\n"
     << "| law | mag | alpha = 100 | alpha = 200 | alpha = 300 | alpha = 400 "
        "|\n|---|---|---|---|---|---|\n";
  const Condition c{"optimal", "chessboard", 360, 50};
  std::string traces;
  for (auto m : {control::AutofocusMethod::thesis_servo, control::AutofocusMethod::visual_servo}) {
    std::vector<control::VisualServoAutofocus::Trace> trace_300;
    double truth_300 = 0;
    for (double mag : {300.0, 1000.0}) {
      md << "| " << (m == control::AutofocusMethod::thesis_servo ? "as written" : "refined")
         << " | " << mag << "x ";
      for (double alpha : {100.0, 200.0, 300.0, 400.0}) {
        std::vector<double> times, frames;
        int ok = 0, early = 0;
        for (int k = 0; k < seeds; ++k) {
          std::vector<control::VisualServoAutofocus::Trace> tr;
          const auto r =
              run_method(m, c, mag, 21 + 1000 * static_cast<std::uint64_t>(k), alpha, &tr);
          times.push_back(r.run.sim_s);
          frames.push_back(r.run.result.frames);
          ok += r.run.result.status == control::AutofocusStatus::converged &&
                std::abs(r.run.result.focus_step - r.truth) <= 1.0;
          early += r.run.result.frames <= 2;
          if (k == 0 && mag == 300 && alpha == 300) trace_300 = tr, truth_300 = r.truth;
        }
        std::sort(times.begin(), times.end());
        std::sort(frames.begin(), frames.end());
        md << "| " << fmt("%.1f s", times[times.size() / 2]) << ", "
           << fmt("%.0f frames", frames[frames.size() / 2]) << ", " << ok << "/" << seeds
           << " within 1, " << early << " stopped by frame 2 ";
      }
      md << "|\n";
      md.flush();
    }
    const bool as_written = m == control::AutofocusMethod::thesis_servo;
    const std::string png =
        as_written ? "focus_fig4_10_thesis_trace.png" : "focus_fig4_10_servo_trace.png";
    write_trace_png(out + "/" + png,
                    std::string(as_written ? "Thesis law as written" : "Refined thesis law") +
                        " (300x, alpha 300): per iteration, truth best step " +
                        fmt("%.1f", truth_300),
                    trace_300);
    traces += std::string("\n") + (as_written ? "As written" : "Refined") +
              ", 300x, alpha 300, seed 21 (truth " + fmt("%.1f", truth_300) +
              "), step / S / lambda / T2 per frame:";
    for (const auto& t : trace_300)
      traces += " " + std::to_string(t.focus_step) + " / " + fmt("%.2f", t.sharpness) + " / " +
                fmt("%.1f", t.lambda) + " / " + fmt("%.3f", t.t2) + ";";
    traces += "\n\n![" + std::string(as_written ? "thesis law as written" : "refined thesis law") +
              " trace](" + png + ")\n";
  }
  md << traces << "\n";
  (void)quick;
}

// ---------------------------------------------------------------------------------------------
void depth_4_19_to_4_21(const std::string& out, std::ostream& md, bool quick) {
  md << "## Figures 4.19-4.21: inter-object depth of gripper and part\n\n";
  auto w = experiments::make_world("gripper_over_parts", 300, 5);
  experiments::FocusRig rig(w);
  const core::FocusCurve& fc = w->focus_curve();
  // Figure 4.19: the whole-range curve has two maxima.
  io::PlotSeries s;
  s.label = "normalised variance, whole field";
  s.markers = false;
  for (int f = 573; f <= 1218; f += quick ? 8 : 4) {
    s.x.push_back(f);
    s.y.push_back(rig.probe(f, control::ScanMode::normal).sharpness);
  }
  io::PlotOptions spec;
  spec.title = "Figure 4.19: gripper over parts, 300x";
  spec.x_label = "focus step";
  spec.y_label = "normalised variance";
  io::write_plot_png(out + "/focus_fig4_19_two_peaks.png", {s}, spec);
  md << "![figure 4.19](focus_fig4_19_two_peaks.png)\n\n";
  rig.probe(static_cast<int>(std::lround(fc.step_for_wd(7.0))), control::ScanMode::normal);
  const cv::Mat view = rig.last_image().clone();
  const double dof_um = w->truth().depth_of_focus_um;  // at the gripper's WD
  const auto objects = vision::rois_from_threshold(view, -1, false, 2000);
  const auto background = vision::rois_from_threshold(view, -1, true, 2000);
  if (objects.empty() || background.empty()) {
    md << "Segmentation found no regions.\n\n";
    return;
  }
  const cv::Rect grip_inside = vision::inscribed_box(objects.front().mask);
  const cv::Rect grip = vision::outline_box(objects.front().mask);
  const cv::Rect part = vision::inscribed_box(background.front().mask);
  cv::Mat shown;
  cv::cvtColor(view, shown, cv::COLOR_GRAY2BGR);
  cv::rectangle(shown, grip, {0, 0, 255}, 2);
  cv::rectangle(shown, part, {0, 200, 0}, 2);
  cv::imwrite(out + "/focus_fig4_20_rois.png", shown);
  md << "ROIs from Otsu thresholding (red: gripper, its inscribed box grown 4 px over its "
        "outline as the depth task does; green: part plane, the largest box inside its "
        "region):\n\n![figure 4.20](focus_fig4_20_rois.png)\n\n";
  // Figure 4.21: each region's own focus curve around its true best step.
  {
    std::vector<io::PlotSeries> curves;
    md << "Per-region focus curves (every step within 40 of the region's truth):\n\n"
       << "| region | truth step | sharpest sampled step | NV there | NV at the truth step "
          "|\n|---|---|---|---|---|\n";
    int k = 0;
    for (const cv::Rect& roi : {grip, part}) {
      const double truth_step = w->best_focus_step_for_region(roi == grip ? grip_inside : roi);
      experiments::FocusRigOptions o;
      o.roi = roi;
      o.search_area_px = 0;
      experiments::FocusRig rr(w, o);
      io::PlotSeries c;
      c.label = k == 0 ? "gripper ROI" : "part ROI";
      c.colour = io::plot_palette()[k];
      const int t0 = static_cast<int>(std::lround(truth_step));
      for (int f = t0 - 40; f <= t0 + 40; f += quick ? 5 : 1) {
        c.x.push_back(f - truth_step);
        c.y.push_back(rr.probe(f, control::ScanMode::normal).sharpness);
      }
      const auto it = std::max_element(c.y.begin(), c.y.end());
      const auto at = std::min_element(
          c.x.begin(), c.x.end(), [](double a, double b) { return std::abs(a) < std::abs(b); });
      md << "| " << c.label << " | " << fmt("%.2f", truth_step) << " | "
         << fmt("%.0f", c.x[it - c.y.begin()] + truth_step) << " | " << fmt("%.3f", *it) << " | "
         << fmt("%.3f", c.y[at - c.x.begin()]) << " |\n";
      const double lo = *std::min_element(c.y.begin(), c.y.end()), hi = *it;
      for (double& v : c.y) v = (v - lo) / std::max(hi - lo, 1e-12);
      curves.push_back(c);
      ++k;
    }
    plot_png(out, "focus_fig4_21_region_curves.png", curves,
             "Figure 4.21: per-region focus curves (normalised)",
             "focus step - region's true best step", "normalised variance (min-max scaled)");
    md << "\n![figure 4.21](focus_fig4_21_region_curves.png)\n\n";
  }
  md << "| region | method | focus step | truth step | WD mm | truth WD mm | frames "
        "|\n|---|---|---|---|---|---|---|\n";
  double wd_est[2][2] = {}, wd_truth[2] = {};
  int r = 0;
  for (const cv::Rect& roi : {grip, part}) {
    const double truth_step = w->best_focus_step_for_region(roi == grip ? grip_inside : roi);
    wd_truth[r] = fc.wd_mm(truth_step);
    int m = 0;
    for (auto method :
         {control::AutofocusMethod::visual_servo, control::AutofocusMethod::bracket_fit}) {
      experiments::FocusRigOptions o;
      o.roi = roi;
      o.search_area_px = 0;
      experiments::FocusRig rr(w, o);
      auto law = control::make_autofocus_law(method, common_for(*w));
      const auto run = rr.run(*law);
      wd_est[r][m] = run.result.wd_mm;
      md << "| " << (r == 0 ? "gripper" : "part") << " | " << control::to_string(method) << " | "
         << run.result.focus_step << " | " << fmt("%.2f", truth_step) << " | "
         << fmt("%.3f", run.result.wd_mm) << " | " << fmt("%.3f", wd_truth[r]) << " | "
         << run.result.frames << " |\n";
      ++m;
    }
    ++r;
  }
  const double truth_um = std::abs(wd_truth[1] - wd_truth[0]) * 1000;
  md << "\n| method | Z_io (eq. 4.24) um | uncertainty um | truth um | error um | depth of focus "
        "um |\n|---|---|---|---|---|---|\n";
  int m = 0;
  for (const char* name : {"visual_servo", "bracket_fit"}) {
    const auto d = vision::inter_object_depth(wd_est[1][m], wd_est[0][m], dof_um, dof_um);
    md << "| " << name << " | " << fmt("%.1f", d.z_io_um) << " | " << fmt("%.1f", d.uncertainty_um)
       << " | " << fmt("%.1f", truth_um) << " | " << fmt("%+.1f", d.z_io_um - truth_um) << " | "
       << fmt("%.1f", dof_um) << " |\n";
    ++m;
  }
  md << "\n";
}

// Inter-object depth over seeds: the gripper and part ROIs of each seed's view (Otsu, at WD
// 7 mm), one bracket-fit run per ROI with `function`, Z_io against the truth of the same ROIs.
struct DepthSweep {
  std::vector<double> err_um;
  double dof_um = 0;
};

DepthSweep depth_seed_sweep(int seeds, vision::SharpnessFunction function, int width,
                            double dwell_ns, int margin) {
  DepthSweep out;
  for (int k = 0; k < seeds; ++k) {
    auto w = experiments::make_world("gripper_over_parts", 300, 5 + 1000 * k, dwell_ns);
    set(*w, "width", width);
    set(*w, "height", width);
    experiments::FocusRig rig(w);
    const core::FocusCurve& fc = w->focus_curve();
    rig.probe(static_cast<int>(std::lround(fc.step_for_wd(7.0))), control::ScanMode::normal);
    const cv::Mat view = rig.last_image().clone();
    out.dof_um = w->truth().depth_of_focus_um;
    const auto objects = vision::rois_from_threshold(view, -1, false, 2000 * width / 512);
    const auto background = vision::rois_from_threshold(view, -1, true, 2000 * width / 512);
    if (objects.empty() || background.empty()) {
      out.err_um.push_back(std::numeric_limits<double>::infinity());
      continue;
    }
    double wd[2], truth[2];
    int r = 0;
    const cv::Rect g0 = vision::outline_box(objects.front().mask, margin);
    const cv::Rect truth_box[2] = {vision::inscribed_box(objects.front().mask),
                                   vision::inscribed_box(background.front().mask)};
    for (const cv::Rect& roi : {g0, truth_box[1]}) {
      truth[r] = fc.wd_mm(w->best_focus_step_for_region(truth_box[r]));
      experiments::FocusRigOptions o;
      o.roi = roi;
      o.search_area_px = 0;
      o.function = function;
      experiments::FocusRig rr(w, o);
      control::BracketFitAutofocus law(common_for(*w));
      const auto res = rr.run(law).result;
      wd[r++] = fc.wd_mm(res.focus_step);
    }
    out.err_um.push_back((std::abs(wd[1] - wd[0]) - std::abs(truth[1] - truth[0])) * 1000);
  }
  return out;
}

void depth_sweep(std::ostream& md, int seeds) {
  md << "### Inter-object depth over " << seeds << " seeds\n\n"
     << "Seeds 5 + 1000 k, 300x; bracket fit per ROI; gripper box: the inscribed box grown by "
        "the margin over the gripper's outline (the depth task's edge_margin_px; auto: width / "
        "128, at least 2 px); error = Z_io - true height difference of the two inscribed "
        "boxes.\n\n| frame | function | margin px | errors um | max abs um | depth of focus um "
        "|\n|---|---|---|---|---|---|\n";
  struct Cell {
    int width;
    double dwell_ns;
    vision::SharpnessFunction f;
    int margin;
  };
  const auto nv = vision::SharpnessFunction::normalized_variance;
  for (const Cell& c : {Cell{512, 360, nv, 0}, Cell{512, 360, nv, 4},
                        Cell{512, 360, vision::SharpnessFunction::vollath_autocorrelation, 0},
                        Cell{256, 10000, nv, 0}, Cell{256, 10000, nv, 2}}) {
    const auto d = depth_seed_sweep(seeds, c.f, c.width, c.dwell_ns, c.margin);
    double worst = 0;
    std::string list;
    for (double e : d.err_um) {
      worst = std::max(worst, std::abs(e));
      list += (list.empty() ? "" : ", ") + fmt("%+.0f", e);
    }
    md << "| " << c.width << " x " << c.width << ", " << c.dwell_ns << " ns | "
       << vision::to_string(c.f) << " | " << c.margin << " | " << list << " | "
       << fmt("%.0f", worst) << " | " << fmt("%.1f", d.dof_um) << " |\n";
    md.flush();
  }
  md << "\n";
}

// ---------------------------------------------------------------------------------------------
void shape_4_26_to_4_31(const std::string& out, std::ostream& md, bool quick) {
  md << "## Figures 4.26-4.31: shape from focus\n\n"
     << "Aperture 100 um (the thesis opens the aperture to shrink the depth of focus), 300x, "
        "512 x 512, 360 ns, local normalised variance in 3 x 3 (eq. 4.25) averaged over 15 x 15 "
        "with "
        "weights from each pixel's 5 x 5 brightness through the stack (edge-aware), Gaussian "
        "sub-step interpolation, height steps re-placed within 5 px by each pixel's 3 x 3 "
        "brightness "
        "through the stack (edge_snap_px 12), median and "
        "peak-ratio outlier rejection, the per-region mode threshold (1.5 steps, regions from Otsu "
        "on the all-in-focus image, as the task), gridfit-style surface (smoothness 2, nodes every "
        "4 px) with "
        "a "
        "robust penalty that keeps steps above one WD step. Height error is the RMS of the focal "
        "WD against the truth "
        "(specimen WD - true height). WD step: the median step of the stack as taken (focus steps "
        "are "
        "integers, about 46 um apart near 10 mm).\n\n"
     << "| scene | images | WD range um | WD step um | depth of focus um | RMS error um (valid "
        "pixels) | RMS error um (whole field) | RMS / step | valid % "
        "|\n|---|---|---|---|---|---|---|---|---|\n";
  struct Scene {
    std::string specimen;
    double wd_hi_um, wd_lo_um, step_um;
  };
  // Gold on carbon twice: a 30 um request (46 um as taken, a third of the depth of focus), and
  // one depth of focus per image as eq. 4.2 and the shape-from-focus task choose it.
  for (const Scene& sc : {Scene{"gripper_over_parts", 10300, 6700, 300},
                          Scene{"gold_on_carbon", 10150, 9850, quick ? 50.0 : 30.0},
                          Scene{"gold_on_carbon", 10420, 9580, 140}}) {
    auto w = experiments::make_world(sc.specimen, 300, 9);
    set(*w, "aperture_um", 100);
    const core::FocusCurve& fc = w->focus_curve();
    experiments::FocusRig rig(w);
    const auto taken = experiments::take_wd_stack(rig, fc, sc.wd_hi_um, sc.wd_lo_um, sc.step_um);
    const std::vector<cv::Mat>& stack = taken.images;
    const std::vector<double>& wd_um = taken.wd_um;
    vision::ShapeFromFocusOptions so;
    so.mode_tolerance_steps = 1.5;  // as the shape-from-focus task
    const auto res = vision::shape_from_focus(stack, wd_um, so);
    const auto err = experiments::shape_error(*w, res, wd_um);
    const double wd_max = err.wd_max_um;
    const cv::Mat &wd_true = err.wd_true_um, &wd_est = err.wd_est_um;
    const double rms_all = err.rms_all_um, rms_valid = err.rms_valid_um;
    const double dof = w->truth().depth_of_focus_um;
    std::vector<double> steps;
    for (std::size_t k = 1; k < wd_um.size(); ++k)
      steps.push_back(std::abs(wd_um[k] - wd_um[k - 1]));
    std::nth_element(steps.begin(), steps.begin() + static_cast<std::ptrdiff_t>(steps.size() / 2),
                     steps.end());
    const double step = steps[steps.size() / 2];
    md << "| " << sc.specimen << " | " << stack.size() << " | " << fmt("%.0f", wd_um.back()) << ".."
       << fmt("%.0f", wd_um.front()) << " | " << fmt("%.0f", step) << " | " << fmt("%.0f", dof)
       << " | " << fmt("%.1f", rms_valid) << " | " << fmt("%.1f", rms_all) << " | "
       << fmt("%.2f", rms_all / step) << " | " << fmt("%.1f", 100 * res.valid_fraction) << " |\n";
    // Renderings: estimated and true height, same colour scale.
    cv::Mat est_h = wd_max - wd_est, true_h = wd_max - wd_true;
    double lo = 0, hi = 0;
    cv::minMaxLoc(true_h, &lo, &hi);
    auto render = [&](const cv::Mat& h, const std::string& name) {
      cv::Mat n, c;
      h.convertTo(n, CV_8U, 255.0 / std::max(hi - lo, 1e-9), -lo * 255.0 / std::max(hi - lo, 1e-9));
      cv::applyColorMap(n, c, cv::COLORMAP_VIRIDIS);
      cv::putText(c, name + fmt(" (%.0f..", lo) + fmt("%.0f um)", hi), {8, 20},
                  cv::FONT_HERSHEY_SIMPLEX, 0.5, {255, 255, 255}, 1);
      return c;
    };
    cv::Mat row;
    cv::hconcat(std::vector<cv::Mat>{render(res.raw_height_um, "raw"), render(est_h, "surface fit"),
                                     render(true_h, "truth")},
                row);
    const std::string name =
        sc.specimen + (sc.step_um >= 100 && sc.specimen == "gold_on_carbon" ? "_dof_step" : "");
    cv::imwrite(out + "/focus_sff_" + name + ".png", row);
    cv::imwrite(out + "/focus_sff_" + name + "_texture.png", res.all_in_focus);
    md.flush();
  }
  md << "\n![gripper](focus_sff_gripper_over_parts.png)\n\n![gold on "
        "carbon](focus_sff_gold_on_carbon.png)\n\n"
     << "![gold on carbon, one depth of focus per image](focus_sff_gold_on_carbon_dof_step.png)\n\n"
     << "Left to right: initial depth map (figure 4.26 / 4.30a), surface approximation (4.27 / "
        "4.30b), truth. All-in-focus textures: focus_sff_*_texture.png (4.28 / 4.31).\n\n";
}

// Shape-from-focus options on the gripper scene over seeds: the default, the per-region mode
// threshold (regions: Otsu on the all-in-focus image), and the aperture of eq. 4.2
// for the stack's step (depth of focus = one step).
void sff_options_sweep(std::ostream& md, int seeds) {
  md << "### Shape from focus: options over " << seeds << " seeds (gripper scene)\n\n"
     << "300x, 512 x 512, 360 ns, 13 images 300 um apart (6.7-10.3 mm), seeds 9 + 1000 k. RMS "
        "over the whole field against the truth, in WD steps.\n\n"
     << "| variant | aperture um | depth of focus um | RMS / step per seed | max "
        "|\n|---|---|---|---|---|\n";
  struct Variant {
    std::string name;
    bool eq_4_2_aperture;
    double mode_tolerance;
  };
  for (const Variant& v : {Variant{"no mode threshold (aperture 100 um)", false, -1},
                           Variant{"mode threshold 1.5 steps", false, 1.5},
                           Variant{"mode threshold 1.0 step", false, 1.0},
                           Variant{"aperture of eq. 4.2, depth of focus <= 1 step", true, -1},
                           Variant{"the same and mode threshold 1.5", true, 1.5}}) {
    std::string list;
    double worst = 0, aperture = 100, dof = 0;
    for (int k = 0; k < seeds; ++k) {
      auto w = experiments::make_world("gripper_over_parts", 300, 9 + 1000 * k);
      const core::FocusCurve& fc = w->focus_curve();
      experiments::FocusRig rig(w);
      rig.probe(863, control::ScanMode::normal);  // sets the truth's pixel size
      const double pixel_um = w->truth().pixel_size_nm * 1e-3;
      if (v.eq_4_2_aperture) {  // the smallest aperture with D = 2 delta Z / A <= the step
        const double need = 2 * pixel_um * 8500 / 300.0;
        aperture = 100;
        for (double a : {70.0, 50.0, 30.0})
          if (a >= need) aperture = a;
      }
      set(*w, "aperture_um", aperture);
      const auto taken = experiments::take_wd_stack(rig, fc, 10300, 6700, 300);
      dof = vision::depth_of_focus_um(pixel_um, aperture, 8.5);
      vision::ShapeFromFocusOptions so;
      so.mode_tolerance_steps = v.mode_tolerance;  // regions: Otsu on the all-in-focus image
      const auto res = vision::shape_from_focus(taken.images, taken.wd_um, so);
      const double e = experiments::shape_error(*w, res, taken.wd_um).rms_all_um / 300.0;
      worst = std::max(worst, e);
      list += (list.empty() ? "" : ", ") + fmt("%.2f", e);
    }
    md << "| " << v.name << " | " << fmt("%.0f", aperture) << " | " << fmt("%.0f", dof) << " | "
       << list << " | " << fmt("%.2f", worst) << " |\n";
    md.flush();
  }
  md << "\n";
}

}  // namespace

int main(int argc, char** argv) {
  std::string out = "docs/results";
  bool quick = false;
  std::string only;
  int seeds = 10;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--out") && i + 1 < argc)
      out = argv[++i];
    else if (!std::strcmp(argv[i], "--seeds") && i + 1 < argc)
      seeds = std::max(1, std::atoi(argv[++i]));
    else if (!std::strcmp(argv[i], "--quick"))
      quick = true;
    else if (!std::strcmp(argv[i], "--only") && i + 1 < argc)
      only = argv[++i];
    else {
      std::fprintf(stderr,
                   "usage: focus_experiments --out DIR [--quick] [--only "
                   "curve|tables|sweep|alpha|depth|depthsweep|sff|sffsweep] [--seeds N]\n");
      return 2;
    }
  }
  try {
    fs::create_directories(out);
    const std::string md_path = out + "/focus" + (only.empty() ? "" : "_" + only) + ".md";
    std::ofstream md(md_path);
    md << "# Focus experiments (thesis chapter 4) on the simulated SEM\n\n"
       << "Regenerate: `build/tools/experiments/focus_experiments --out docs/results"
       << (quick ? " --quick" : "") << (only.empty() ? "" : " --only " + only)
       << "` (or `./run experiments`). Every number below was "
       << "measured by that command; the truth columns come from the simulator.\n\n";
    if (only.empty() || only == "curve") figure_4_6(out, md, quick);
    if (only.empty() || only == "tables") tables_4_3_to_4_6(out, md, quick);
    if (only.empty() || only == "sweep") seed_sweep(md, quick ? 2 : seeds);
    if (only.empty() || only == "alpha") table_4_7(out, md, quick, quick ? 2 : std::min(seeds, 5));
    if (only.empty() || only == "depth") depth_4_19_to_4_21(out, md, quick);
    if (only.empty() || only == "depth" || only == "depthsweep") depth_sweep(md, quick ? 2 : seeds);
    if (only.empty() || only == "sff") shape_4_26_to_4_31(out, md, quick);
    if (only == "sffsweep") sff_options_sweep(md, quick ? 1 : std::min(seeds, 3));
    std::printf("wrote %s\n", md_path.c_str());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "focus_experiments: %s\n", e.what());
    return 1;
  }
  return 0;
}
