// Nanopositioning experiments on the simulated SEM (thesis chapter 5): hysteresis identified from
// images alone and compensated, stage-to-image calibration, cost surfaces (figures 5.9 and 5.20)
// and visual servoing accuracy (table 5.3), measured against the simulator's true stage position.
// The stage is driven through the real NV 40/3 driver talking to the fake amplifier over a
// pseudo-terminal, the fake acting on the simulated piezo stage.
//
//   servo_experiments [--out DIR] [--quick] [--seeds N]
//   servo_experiments jitter [--out DIR] [--quick] [--seeds N]   (scan-line jitter section only)
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "doc_section.hpp"
#include "semservo/control/hysteresis.hpp"
#include "semservo/control/servo.hpp"
#include "semservo/io/plot.hpp"
#include "semservo/vision/registration.hpp"
#include "servo_rig.hpp"

namespace {

using namespace semservo;
using control::PiCompensator;
using Eigen::Vector2d;
using experiments::AxisSweep;
using experiments::Condition;
using experiments::HysteresisResult;
using experiments::Positioner;
using experiments::RunResult;
using experiments::shift_px;
using Rig = experiments::ServoRig;

const char* kCommand = "build/tools/experiments/servo_experiments --out docs/results";

io::PlotOptions plot_spec(std::string title, std::string x_label, std::string y_label) {
  io::PlotOptions p;
  p.title = std::move(title);
  p.x_label = std::move(x_label);
  p.y_label = std::move(y_label);
  return p;
}

struct Report {
  std::ostringstream md;
  std::string out_dir;
};

// ------------------------------------------------------------------ hysteresis

HysteresisResult run_hysteresis(Report& r, bool quick) {
  r.md
      << "## Hysteresis: identification from images and feed-forward compensation\n\n"
      << "Stage: the simulated TRITOR-like piezo platform, driven through the NV 40/3 driver and "
         "the fake amplifier over a pseudo-terminal. Sweep -19 -> 110 -> -19 V in 1 V steps per "
         "axis (thesis 5.3.2); displacement measured by sub-pixel phase correlation of 300x frames "
         "against the first frame (pixel size from eq. 5.44); the simulator's true stage position "
         "plays the thesis' laser interferometer and is used only to score.\n\n";
  Rig rig(300, 1440, 11);
  HysteresisResult out;
  r.md << "| axis | loop width (truth) | image-measured vs true displacement, max | PI model vs "
          "truth, max | thesis polynomials vs truth, max |\n|---|---|---|---|---|\n";
  std::vector<io::PlotSeries> loops;
  AxisSweep sweeps[2];
  for (int axis = 0; axis < 2; ++axis) {
    sweeps[axis] = experiments::sweep_axis(rig, axis);
    const auto& s = sweeps[axis];
    const double loop = control::loop_width_fraction(s.v, s.d_true_um);
    out.model[axis] = experiments::identify_pi(s);
    const auto pred = control::simulate(out.model[axis], s.v);
    const auto poly = control::fit_sweep_polynomials(s.v, s.d_image_um);
    // Polynomial model error in displacement: invert V(d) on each branch by bisection.
    std::vector<double> poly_d;
    const auto top =
        static_cast<std::size_t>(std::max_element(s.v.begin(), s.v.end()) - s.v.begin());
    for (std::size_t i = 0; i < s.v.size(); ++i) {
      const auto& br = i <= top ? poly.ascending : poly.descending;
      double lo = -5, hi = 120;
      for (int k = 0; k < 60; ++k) {
        const double mid = 0.5 * (lo + hi);
        (br.voltage_v(mid) < s.v[i] ? lo : hi) = mid;
      }
      poly_d.push_back(0.5 * (lo + hi));
    }
    r.md << fmt::format("| {} | {:.1f} % | {:.2f} % | {:.2f} % | {:.2f} % |\n",
                        axis == 0 ? "x" : "y", loop * 100,
                        control::max_error_fraction(s.d_image_um, s.d_true_um, s.d_true_um) * 100,
                        control::max_error_fraction(pred, s.d_true_um, s.d_true_um) * 100,
                        control::max_error_fraction(poly_d, s.d_true_um, s.d_true_um) * 100);
    semservo::io::PlotSeries tr{.label = std::string(axis == 0 ? "x" : "y") + " true",
                                .x = s.v,
                                .y = s.d_true_um,
                                .colour = semservo::io::plot_palette()[axis * 2]};
    semservo::io::PlotSeries im{.label = std::string(axis == 0 ? "x" : "y") + " from images",
                                .x = s.v,
                                .y = s.d_image_um,
                                .markers = true,
                                .line = false,
                                .colour = semservo::io::plot_palette()[axis * 2 + 1]};
    loops.push_back(tr);
    loops.push_back(im);
  }
  r.md << "\n(percentages of the displacement range of the sweep)\n\n";
  io::write_plot_png(r.out_dir + "/servo_hysteresis_loops.png", loops,
                     plot_spec("Hysteresis loops (thesis fig. 5.7): truth and measured from images",
                               "voltage (V)", "displacement (um)"));

  // Compensation: track a trajectory with major and minor loops on x, three ways.
  const auto& s = sweeps[0];
  const auto [ymin, ymax] = std::minmax_element(s.d_true_um.begin(), s.d_true_um.end());
  const double lo = *ymin + 1.5, hi = *ymax - 1.5;
  std::vector<double> desired{lo};
  auto ramp = [&](double a, double b, int n) {
    for (int i = 1; i <= n; ++i) desired.push_back(a + (b - a) * i / n);
  };
  const int n = quick ? 40 : 80;
  ramp(lo, hi, n);
  ramp(hi, lo + 0.3 * (hi - lo), n / 2);
  ramp(lo + 0.3 * (hi - lo), lo + 0.75 * (hi - lo), n / 3);
  ramp(lo + 0.75 * (hi - lo), lo, n / 2);
  const double range = *ymax - *ymin;
  const double gain = (s.d_image_um[129] - s.d_image_um[0]) / (110.0 + 19.0);
  // Same pace as the sweep and the servo loop: one frame per set point (creep is rate-dependent).
  // Displacement of the axis now, measured from an image against the sweep's first frame.
  auto measured_um = [&]() {
    vision::PhaseCorrelator pc;
    pc.set_reference(s.ref);
    return shift_px(pc, rig.frame()).dot(s.dir) * rig.pixel_um();
  };
  // Scored in the identification's frame: displacement from the true position at the sweep's
  // first frame, which is the zero the models describe.
  auto track = [&](auto&& voltage_for, auto&& before) {
    rig.set_v({-19, -19});
    rig.world().advance_time_s(60);  // let the creep of earlier moves die down
    before();
    std::vector<double> got;
    for (double d : desired) {
      rig.set_v({voltage_for(d), -19});
      (void)rig.frame();
      got.push_back(rig.truth_um()[0] - s.t0_um);
    }
    // The open-loop stage has no absolute zero: split the error into its mean (the zero point,
    // which creep of earlier moves shifts) and what remains about it (residual hysteresis).
    double mean = 0;
    for (std::size_t i = 0; i < got.size(); ++i) mean += (got[i] - desired[i]) / got.size();
    double e = 0, e_about = 0;
    for (std::size_t i = 0; i < got.size(); ++i) {
      e = std::max(e, std::abs(got[i] - desired[i]));
      e_about = std::max(e_about, std::abs(got[i] - desired[i] - mean));
    }
    return std::make_tuple(got, e / range, e_about / range, mean);
  };
  auto nothing = [] {};
  auto [lin, lin_e, lin_h, lin_m] = track([&](double d) { return -19.0 + d / gain; }, nothing);
  control::PolynomialCompensator poly_comp(control::fit_sweep_polynomials(s.v, s.d_image_um), -20,
                                           130);
  auto [pol, pol_e, pol_h, pol_m] =
      track([&](double d) { return poly_comp.voltage_for_um(d); }, nothing);
  PiCompensator pi_comp(out.model[0]);
  pi_comp.reset(-19);
  auto [pic, pi_e, pi_h, pi_m] =
      track([&](double d) { return pi_comp.voltage_for_um(d); }, nothing);
  // The same with the zero point measured again from one image before the run.
  PiCompensator pi_rz(out.model[0]);
  double zero_um = 0;
  auto [piz, piz_e, piz_h, piz_m] = track([&](double d) { return pi_rz.voltage_for_um(d); },
                                          [&] {
                                            pi_rz.reset(-19);
                                            zero_um = measured_um();
                                            pi_rz.rezero(zero_um);
                                          });
  {
    std::ofstream csv(r.out_dir + "/servo_hysteresis_tracking.csv");
    csv << "desired_um,linear_um,polynomial_um,pi_um,pi_rezeroed_um\n";
    for (std::size_t i = 0; i < desired.size(); ++i)
      csv << fmt::format("{:.4f},{:.4f},{:.4f},{:.4f},{:.4f}\n", desired[i], lin[i], pol[i], pic[i],
                         piz[i]);
  }
  r.md << "Tracking a trajectory with major and minor loops on x (" << desired.size()
       << " set points), max |achieved - desired| as a fraction of the range:\n\n"
       << "| feed-forward | max error | max error about the mean (residual hysteresis) | mean "
          "offset |\n|---|---|---|---|\n"
       << fmt::format("| linear (no compensation) | {:.2f} % | {:.2f} % | {:+.2f} um |\n",
                      lin_e * 100, lin_h * 100, lin_m)
       << fmt::format(
              "| thesis branch polynomials (eq. 5.9-5.12) | {:.2f} % | {:.2f} % | {:+.2f} um |\n",
              pol_e * 100, pol_h * 100, pol_m)
       << fmt::format("| Prandtl-Ishlinskii inverse | {:.2f} % | {:.2f} % | {:+.2f} um |\n",
                      pi_e * 100, pi_h * 100, pi_m)
       << fmt::format(
              "| Prandtl-Ishlinskii inverse, zero re-measured from one image | {:.2f} % | {:.2f} % "
              "| {:+.2f} um |\n\n",
              piz_e * 100, piz_h * 100, piz_m)
       << "The set points are paced like the servo loop (one frame each); errors are displacements "
          "from the true position at the sweep's first frame, the zero the models describe. Each "
          "run "
          "starts after a minute at -19 V. The mean offset is the open-loop stage's zero point, "
          "shifted by the creep of earlier moves (the simulator creeps 1.5 % per decade): "
          "feed-forward alone cannot see it, one image registered against the sweep's first frame "
          "measures it (`PiCompensator::rezero`, here "
       << fmt::format("{:+.2f} um", zero_um)
       << " at -19 V). Tracking data: `servo_hysteresis_tracking.csv`.\n\n"
       << "![hysteresis "
          "loops](servo_hysteresis_loops.png)\n![compensation](servo_hysteresis_compensation.png)"
          "\n\n";
  io::write_plot_png(
      r.out_dir + "/servo_hysteresis_compensation.png",
      {{.label = "linear", .x = desired, .y = lin, .colour = io::plot_palette()[1]},
       {.label = "thesis polynomials", .x = desired, .y = pol, .colour = io::plot_palette()[4]},
       {.label = "PI inverse", .x = desired, .y = pic, .colour = io::plot_palette()[2]},
       {.label = "PI inverse, zero re-measured",
        .x = desired,
        .y = piz,
        .colour = io::plot_palette()[3]}},
      plot_spec("Achieved vs desired displacement, x axis", "desired (um)", "achieved (um)"));
  fmt::print(
      "hysteresis: residual (max / about the mean) linear {:.2f} / {:.2f} %, polynomial "
      "{:.2f} / {:.2f} %, PI {:.2f} / {:.2f} %, PI with the zero re-measured {:.2f} / {:.2f} %\n",
      lin_e * 100, lin_h * 100, pol_e * 100, pol_h * 100, pi_e * 100, pi_h * 100, piz_e * 100,
      piz_h * 100);
  return out;
}

// ------------------------------------------------------------------ servo runs

enum class Method { photometric, photometric_raw, fourier };
const char* method_name(Method m) {
  return m == Method::fourier       ? "Fourier"
         : m == Method::photometric ? "photometric"
                                    : "photometric, raw intensities (thesis)";
}

/// Each law's convergence threshold (px).
double threshold_px(Method m) { return m == Method::fourier ? 0.1 : 0.2; }

RunResult servo_run(const Condition& c, Method method, const HysteresisResult& hyst,
                    std::uint64_t seed, std::ofstream& log) {
  Rig rig(c.mag, c.dwell_ns, seed, c.jitter_px_rms);
  Positioner pos(rig, hyst);
  const experiments::Taught taught = experiments::teach(pos, c);
  pos.set_v(c.start_v);  // return to the start
  std::unique_ptr<experiments::ServoLaw> law;
  if (method == Method::fourier) {
    law = std::make_unique<experiments::FourierLaw>(taught);
  } else {
    control::PhotometricOptions po;
    if (method == Method::photometric_raw) po.normalise = false;  // the thesis' raw intensities
    law = std::make_unique<experiments::PhotometricLaw>(taught, po);
  }
  control::ConvergenceOptions co;
  co.threshold_px = threshold_px(method);
  co.max_iterations = 20;
  co.max_error_px = 400;
  return experiments::servo_loop(pos, c, taught, *law, co, log,
                                 fmt::format("{},{},{}", c.name, method_name(method), seed));
}

/// One table cell: the mean over its seeds' runs, the worst error and the stop states seen.
struct CellStats {
  int seeds = 1;
  double ex = 0, ey = 0, epx = 0, worst = 0, iters = 0, snr = 0;
  std::string states;
  void add(const RunResult& res) {
    ex += res.err_um.x() / seeds;
    ey += res.err_um.y() / seeds;
    epx += res.err_px / seeds;
    worst = std::max(worst, res.err_px);
    iters += static_cast<double>(res.iterations) / seeds;
    snr += res.snr_db / seeds;
    if (states.find(res.state) == std::string::npos)
      states += (states.empty() ? "" : ", ") + res.state;
  }
};

void run_servo(Report& r, const HysteresisResult& hyst, bool quick, int seeds) {
  // Desired and start voltages as in the thesis (5.4.2-5.5.5); at 800x the start is nearer so
  // the desired and start images overlap (the thesis' -19 V start is 50 um away = 190 px).
  const std::vector<Condition> conds = {
      {"optimal speed (300x, 720 ns)", 300, 720, {50, 60}, {-19, -19}, false},
      {"high scan rate (300x, 360 ns)", 300, 360, {50, 60}, {-19, -19}, false},
      {"high magnification (800x, 360 ns)", 800, 360, {40, 50}, {20, 30}, false},
      {"unstable brightness/contrast (300x, 720 ns)", 300, 720, {50, 60}, {-19, -19}, true},
  };
  std::ofstream log(r.out_dir + "/servo_iterations.csv");
  log << "condition,method,seed,iteration,frame,vx_v,vy_v,estimated_error_px,gain,snr_db\n";
  r.md << "## Visual servoing accuracy (thesis table 5.3)\n\n"
       << "Teach by showing on the simulated microparts specimen (512x512 frames, drift off): the "
          "stage is driven to the desired voltages, I* is recorded, the stage returns to the start "
          "and the law servos back; each iteration uses one frame scanned after the last move "
          "settled, its displacement goes through eq. 5.27 and the PI inverse to the amplifier. "
          "Calibration cVp by +-5 um moves (2 um at 800x). Error = |final true stage position - "
          "true position at I*|, per axis in um and as a norm in pixels; "
       << seeds << " seed(s) per cell (mean, worst in brackets); at most 20 iterations.\n\n"
       << "| condition | SNR of I* (dB) | method | x (um) | y (um) | error (px) | iterations | "
          "stop |\n|---|---|---|---|---|---|---|---|\n";
  std::vector<io::PlotSeries> curves;
  int ci = 0;
  for (const auto& c : conds) {
    std::vector<Method> methods{Method::photometric, Method::fourier};
    if (c.unstable) methods.push_back(Method::photometric_raw);
    for (Method m : methods) {
      CellStats cell{.seeds = seeds};
      for (int s = 0; s < seeds; ++s) {
        const auto res = servo_run(c, m, hyst, 100 + static_cast<std::uint64_t>(s), log);
        cell.add(res);
        if (s == 0) {
          std::vector<double> it;
          for (std::size_t i = 0; i < res.true_error.size(); ++i)
            it.push_back(static_cast<double>(i));
          std::vector<double> logerr;
          for (double e : res.true_error) logerr.push_back(std::log10(std::max(e, 1e-3)));
          curves.push_back(
              {.label = fmt::format("{} / {}", c.name.substr(0, c.name.find(' ')), method_name(m)),
               .x = it,
               .y = logerr,
               .markers = true,
               .colour = io::plot_palette()[ci % io::plot_palette().size()]});
          ++ci;
        }
        fmt::print("{} / {} / seed {}: {:.3f} px, {} iterations, {}\n", c.name, method_name(m), s,
                   res.err_px, res.iterations, res.state);
      }
      r.md << fmt::format(
          "| {} | {:.1f} | {} | {:.3f} | {:.3f} | {:.3f} ({:.3f}) | {:.1f} | {} |\n", c.name,
          cell.snr, method_name(m), cell.ex, cell.ey, cell.epx, cell.worst, cell.iters,
          cell.states);
    }
  }
  r.md << "\nThesis table 5.3 for comparison (accuracy estimated from the final error image): "
          "intensity method 0.707/1.414 um (optimal), 1.061/2.123 um (high rate), 0.398/0.531 um "
          "(800x); Fourier method 0.707/0.707, 0.707/0.707, 0.265/0.265 um; the intensity method "
          "failed under unstable brightness/contrast.\n\n"
       << "![true error per iteration](servo_error_per_iteration.png)\n\n"
       << "Per-iteration log (frame, voltages, estimated error, gain, SNR): "
          "`servo_iterations.csv`.\n\n";
  io::write_plot_png(
      r.out_dir + "/servo_error_per_iteration.png", curves,
      plot_spec("True positioning error per iteration (seed 0)", "iteration", "log10 error (px)"));
  (void)quick;
}

// ------------------------------------------------------------------ scan-line jitter

const char* const kJitterHeading = "## Under scan-line jitter";

/// Both laws' final positioning error with 0.3 px RMS scan-line jitter on every frame (I* and
/// the servo's frames) beside none, at the optimal-speed condition (issue O, item 3).
std::string servo_jitter_section(const HysteresisResult& hyst, int seeds,
                                 const std::string& out_dir) {
  std::ostringstream md;
  std::ofstream log(out_dir + "/servo_jitter_iterations.csv");
  log << "condition,method,seed,iteration,frame,vx_v,vy_v,estimated_error_px,gain,snr_db\n";
  md << kJitterHeading << "\n\n"
     << "The condition *optimal speed (300x, 720 ns)* of the table above, every frame (I* and "
        "the servo's) scanned with line-start jitter of 0.3 px RMS along x (simulator "
        "`[artefacts] jitter_px_rms`) beside none; "
     << seeds
     << " seed(s) per row (mean, worst in brackets), seeds from 100 as in the table above; the "
        "rows without jitter are run here again, beside the jittered ones. Each frame's "
        "registration against I* carries the jitter's share sigma_j sqrt(2 / H_eff) in x "
        "(docs/results/drift.md, \"Under scan-line jitter\": about 0.02 px at 512 lines on gold "
        "on carbon; H_eff depends on how the specimen's x-gradient is spread over the "
        "lines).\n\n"
     << "| jitter (px RMS) | method | x (um) | y (um) | error (px) | iterations | stop |\n"
        "|---|---|---|---|---|---|---|\n";
  std::ostringstream reading;
  reading << "\nWith 0.3 px jitter";
  for (Method m : {Method::photometric, Method::fourier}) {
    CellStats none;
    for (double jitter : {0.0, 0.3}) {
      const Condition c{
          "optimal speed (300x, 720 ns)", 300, 720, {50, 60}, {-19, -19}, false, jitter};
      CellStats cell{.seeds = seeds};
      for (int sd = 0; sd < seeds; ++sd) {
        const auto res = servo_run(c, m, hyst, 100 + static_cast<std::uint64_t>(sd), log);
        cell.add(res);
        fmt::print("jitter {} / {} / seed {}: {:.3f} px, {} iterations, {}\n", jitter,
                   method_name(m), sd, res.err_px, res.iterations, res.state);
      }
      md << fmt::format("| {:.1f} | {} | {:.3f} | {:.3f} | {:.3f} ({:.3f}) | {:.1f} | {} |\n",
                        jitter, method_name(m), cell.ex, cell.ey, cell.epx, cell.worst, cell.iters,
                        cell.states);
      if (jitter == 0) none = cell;
      const double threshold = threshold_px(m);
      if (jitter > 0)
        reading << fmt::format(
            "{} the {} law ends {:.3f} px from I*'s position on average (none: {:.3f}), worst "
            "{:.3f} px, {} its {:.1f} px convergence threshold",
            m == Method::fourier ? "; and" : "", method_name(m), cell.epx, none.epx, cell.worst,
            cell.worst <= threshold ? "within" : "beyond", threshold);
    }
  }
  md << reading.str() << ".\n"
     << "\nRegenerate this section alone: `build/tools/experiments/servo_experiments jitter --out "
        "docs/results --seeds "
     << seeds
     << "` (it replaces the section in servo.md; the hysteresis identification runs first, "
        "unreported). Per-iteration log: `servo_jitter_iterations.csv`.\n";
  return md.str();
}

// ------------------------------------------------------------------ cost surfaces

void heatmap(const std::string& path, const std::vector<double>& values, int n, double half_um,
             const std::string& title) {
  const auto [mn, mx] = std::minmax_element(values.begin(), values.end());
  cv::Mat grey(n, n, CV_8U);
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j)
      grey.at<std::uint8_t>(i, j) = static_cast<std::uint8_t>(
          std::lround(255.0 * (values[static_cast<std::size_t>(i * n + j)] - *mn) /
                      std::max(*mx - *mn, 1e-12)));
  cv::Mat big, colour;
  cv::resize(grey, big, cv::Size(420, 420), 0, 0, cv::INTER_NEAREST);
  cv::applyColorMap(big, colour, cv::COLORMAP_VIRIDIS);
  cv::Mat canvas(520, 520, CV_8UC3, cv::Scalar(255, 255, 255));
  colour.copyTo(canvas(cv::Rect(70, 60, 420, 420)));
  cv::putText(canvas, title, {10, 22}, cv::FONT_HERSHEY_SIMPLEX, 0.5, {0, 0, 0}, 1, cv::LINE_AA);
  cv::putText(canvas, fmt::format("dark = low: min {:.3g}, max {:.3g}", *mn, *mx), {10, 46},
              cv::FONT_HERSHEY_SIMPLEX, 0.45, {0, 0, 0}, 1, cv::LINE_AA);
  cv::putText(canvas, fmt::format("stage x offset -{:.0f}..+{:.0f} um ->", half_um, half_um),
              {120, 505}, cv::FONT_HERSHEY_SIMPLEX, 0.45, {0, 0, 0}, 1, cv::LINE_AA);
  cv::putText(canvas, "y", {40, 270}, cv::FONT_HERSHEY_SIMPLEX, 0.5, {0, 0, 0}, 1, cv::LINE_AA);
  cv::imwrite(path, canvas);
}

void run_cost_surfaces(Report& r, const HysteresisResult& hyst, bool quick) {
  Rig rig(300, 720, 21);
  Positioner pos(rig, hyst);
  pos.set_v({50, 60});
  const Vector2d d_star = pos.predicted_um();
  const cv::Mat desired = rig.frame();
  const Vector2d p_star = rig.truth_um();
  const int n = quick ? 9 : 15;
  const double half = 14.0;  // um, about 20 px at 300x
  control::PhotometricOptions raw;
  raw.normalise = false;
  raw.blur_sigmas_px = {0.0};
  control::PhotometricServo photo_raw(desired, control::StageImageCalibration{}, raw);
  control::PhotometricServo photo_norm(desired, control::StageImageCalibration{}, {});
  vision::PhaseCorrelator pc;
  pc.set_reference(desired);
  std::vector<double> c_raw, c_norm, c_fourier;
  std::vector<Vector2d> true_off;
  std::ofstream csv(r.out_dir + "/servo_cost_surfaces.csv");
  csv << "dx_um,dy_um,true_dx_um,true_dy_um,photometric_raw,photometric_normalised_sigma12,fourier_"
         "error_px\n";
  for (int i = 0; i < n; ++i) {
    for (int j = 0; j < n; ++j) {
      const Vector2d off(-half + 2 * half * j / (n - 1), -half + 2 * half * i / (n - 1));
      pos.move_to_um(d_star + off);
      const cv::Mat cur = rig.frame();
      const Vector2d t = rig.truth_um() - p_star;  // truth at the end of this frame's scan
      true_off.push_back(t);
      c_raw.push_back(photo_raw.cost(cur, 0));
      c_norm.push_back(photo_norm.cost(cur, 0));
      const auto reg = pc.estimate(cur);
      c_fourier.push_back(reg.ok ? std::hypot(reg.dx_px, reg.dy_px) : NAN);
      csv << fmt::format("{:.2f},{:.2f},{:.3f},{:.3f},{:.5g},{:.5g},{:.4f}\n", off.x(), off.y(),
                         t.x(), t.y(), c_raw.back(), c_norm.back(), c_fourier.back());
    }
  }
  heatmap(r.out_dir + "/servo_cost_photometric.png", c_raw, n, half,
          "Photometric cost e'e/N, raw intensities (fig. 5.9)");
  heatmap(r.out_dir + "/servo_cost_photometric_normalised.png", c_norm, n, half,
          "Photometric cost, normalised, sigma 12 px");
  heatmap(r.out_dir + "/servo_cost_fourier.png", c_fourier, n, half,
          "Fourier task function |tau| (px) (fig. 5.20)");
  // Smoothness: fraction of grid neighbours (towards the centre) where the cost decreases.
  auto monotone = [&](const std::vector<double>& c) {
    int good = 0, total = 0;
    const int m = n / 2;
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        if (i == m && j == m) continue;
        const int ii = i + (i < m) - (i > m), jj = j + (j < m) - (j > m);
        ++total;
        if (c[static_cast<std::size_t>(ii * n + jj)] < c[static_cast<std::size_t>(i * n + j)])
          ++good;
      }
    return 100.0 * good / total;
  };
  const auto argmin = [&](const std::vector<double>& c) {
    const auto k = static_cast<int>(std::min_element(c.begin(), c.end()) - c.begin());
    const Vector2d t = true_off[static_cast<std::size_t>(k)];
    return fmt::format("({:+.1f}, {:+.1f}) um, true offset ({:+.2f}, {:+.2f}) um",
                       -half + 2 * half * (k % n) / (n - 1), -half + 2 * half * (k / n) / (n - 1),
                       t.x(), t.y());
  };
  r.md << "## Cost surfaces (thesis figures 5.9 and 5.20)\n\n"
       << fmt::format(
              "Stage moved on a {}x{} grid of +-{:.0f} um around the desired position (300x, "
              "720 ns, about {:.1f} um/px); one frame per point.\n\n",
              n, n, half, rig.pixel_um())
       << "Grid points are commanded through the PI inverse, so the stage lands up to a couple of "
          "um off the nominal point (creep, model error); the true offset of the minimum is "
          "given.\n\n"
       << "| cost | minimum at (commanded offset, true offset) | steps towards the centre that "
          "decrease the cost |\n|---|---|---|\n"
       << fmt::format("| photometric, raw intensities (eq. 5.15) | {} | {:.0f} % |\n",
                      argmin(c_raw), monotone(c_raw))
       << fmt::format("| photometric, normalised, sigma 12 px | {} | {:.0f} % |\n", argmin(c_norm),
                      monotone(c_norm))
       << fmt::format("| Fourier task function abs(tau) | {} | {:.0f} % |\n\n", argmin(c_fourier),
                      monotone(c_fourier))
       << "![photometric raw](servo_cost_photometric.png) ![photometric "
          "normalised](servo_cost_photometric_normalised.png) "
          "![Fourier](servo_cost_fourier.png)\n\nValues: `servo_cost_surfaces.csv`.\n\n";
}

void run_calibration(Report& r, const HysteresisResult& hyst) {
  r.md << "## Stage-to-image calibration cVp (small moves)\n\n"
       << "Rotation is the angle of the stage x axis on screen, counter-clockwise positive with y "
          "down; the simulator's stage_rotation_deg turns the stage axes clockwise on screen "
          "(expected about -2 deg).\n\n"
       << "| magnification | step | rotation (deg) | sim stage_rotation_deg | scale x (px/um) | "
          "scale y (px/um) | 1/pixel size (px/um) |\n|---|---|---|---|---|---|---|\n";
  for (double mag : {300.0, 800.0}) {
    Rig rig(mag, 720, 31);
    Positioner pos(rig, hyst);
    pos.set_v({40, 40});
    const double step = mag >= 600 ? 2.0 : 5.0;
    const auto c = calibrate(pos, step);
    r.md << fmt::format("| {:.0f}x | +-{:.0f} um | {:.2f} | {:.2f} | {:.4f} | {:.4f} | {:.4f} |\n",
                        mag, step, c.rotation_deg(), rig.world().truth().stage_rotation_deg,
                        c.scale_px_per_um(0), c.scale_px_per_um(1), 1.0 / rig.pixel_um());
  }
  r.md << "\n(the scale includes the residual error of the hysteresis model used to make the "
          "moves)\n\n";
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Nanopositioning experiments (thesis chapter 5) on the simulated SEM"};
  std::string out = "docs/results";
  bool quick = false;
  int seeds = 0;
  app.add_option("--out", out, "output directory for markdown, CSV and PNG");
  app.add_flag("--quick", quick, "fewer grid points and seeds");
  app.add_option("--seeds", seeds, "seeds per servo condition (default 3, quick 1)");
  auto* jitter = app.add_subcommand(
      "jitter", "only the section 'Under scan-line jitter', replaced in OUT/servo.md");
  jitter->add_option("--out", out, "output directory");
  jitter->add_option("--seeds", seeds, "seeds per row (default 3, quick 1)");
  jitter->add_flag("--quick", quick, "fewer sweep points and seeds");
  CLI11_PARSE(app, argc, argv);
  if (seeds <= 0) seeds = quick ? 1 : 3;
  Report r;
  r.out_dir = out;
  if (jitter->parsed()) {
    Report unused;  // the identification's page and plots stay out of OUT
    unused.out_dir = (std::filesystem::temp_directory_path() / "servo_jitter_hysteresis").string();
    std::filesystem::create_directories(unused.out_dir);
    const auto hyst = run_hysteresis(unused, quick);
    experiments::replace_doc_section(out + "/servo.md", kJitterHeading,
                                     servo_jitter_section(hyst, seeds, out));
    fmt::print("wrote the jitter section of {}/servo.md\n", out);
    return 0;
  }
  const auto t0 = std::chrono::steady_clock::now();
  r.md << "# Nanopositioning on the simulated SEM (thesis chapter 5)\n\n"
       << "Reproduce with `" << kCommand << (quick ? " --quick" : "")
       << "` (or `./run experiments`).\n\n";
  const auto hyst = run_hysteresis(r, quick);
  run_calibration(r, hyst);
  run_cost_surfaces(r, hyst, quick);
  run_servo(r, hyst, quick, seeds);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  r.md << fmt::format("Run time {:.0f} s.\n\n", secs);
  r.md << servo_jitter_section(hyst, seeds, out);  // last: `jitter` replaces it in place
  // The section visp_servo_experiment writes (run after this program) stays as it was.
  const std::string visp =
      experiments::doc_section(experiments::read_text(out + "/servo.md"), "## Beside ViSP");
  if (!visp.empty()) r.md << "\n" << visp;
  std::ofstream(out + "/servo.md") << r.md.str();
  fmt::print("wrote {}/servo.md ({:.0f} s)\n", out, secs);
  return 0;
}
