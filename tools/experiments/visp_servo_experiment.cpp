// ViSP's photometric visual servo (vpFeatureLuminance + vpServo) beside semservo's photometric and
// Fourier laws on the same simulated plant: the NV 40/3 driver -> PTY -> fake amplifier -> the
// simulated piezo stage with its hysteresis and creep, compensated by the Prandtl-Ishlinskii
// model identified from images; the same teach by showing, start poses, noise and seeds as the
// table 5.3 experiment (servo_experiments). Measures, by the simulator's truth: iterations, final
// error, the convergence domain over a ladder of start offsets and directions, and the CPU time of
// one law step. Writes the section "Beside ViSP" of OUT/servo.md. This is the only program that
// uses ViSP; the daemons and libraries never do.
//
//   visp_servo_experiment [--out DIR] [--quick | --smoke] [--seeds N] [--offsets 2,4,...]
//                         [--directions N] [--expect-converge-px X]
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <numeric>
#include <sstream>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <CLI/CLI.hpp>
#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>

#include "doc_section.hpp"
#include "servo_rig.hpp"
#include "visp_photometric.hpp"

namespace {

using namespace semservo;
using Eigen::Vector2d;
using experiments::Condition;
using experiments::RunResult;
using experiments::Taught;

const char* const kHeading = "## Beside ViSP";

/// ViSP's photometric servo as the loop sees it (the mapping: visp_photometric.cpp).
class VispPhotometricLaw final : public experiments::ServoLaw {
 public:
  VispPhotometricLaw(const Taught& t, double pixel_um, double lambda)
      : J_(t.calib.px_per_um),
        lambda_(lambda),
        visp_(t.desired, {J_(0, 0), J_(0, 1), J_(1, 0), J_(1, 1)}, pixel_um, lambda) {}

  experiments::LawStep step(const cv::Mat& current) override {
    const auto q = visp_.step(current);
    experiments::LawStep out;
    out.d_um = Vector2d(q[0], q[1]);
    out.error_px = (J_ * out.d_um).norm() / lambda_;  // the Gauss-Newton step's image length
    out.gain = lambda_;
    return out;
  }

 private:
  Eigen::Matrix2d J_;
  double lambda_;
  experiments::VispPhotometric visp_;
};

enum class Method { visp, photometric, fourier };
constexpr Method kMethods[] = {Method::visp, Method::photometric, Method::fourier};

const char* method_name(Method m) {
  switch (m) {
    case Method::visp:
      return "ViSP photometric (vpFeatureLuminance + vpServo)";
    case Method::photometric:
      return "semservo photometric";
    case Method::fourier:
      return "semservo Fourier";
  }
  return "?";
}

/// Each law's convergence threshold (px): the photometric laws' estimate is the Gauss-Newton
/// step, as in the table 5.3 experiment.
double threshold_px(Method m) { return m == Method::fourier ? 0.1 : 0.2; }

struct Settings {
  double visp_lambda = 1.0;
  int max_iterations = 20;
  double success_px = 0.5;  ///< a run counts as converged below this true final error
};

std::unique_ptr<experiments::ServoLaw> make_law(Method m, const Taught& t, double pixel_um,
                                                const Settings& set) {
  switch (m) {
    case Method::visp:
      return std::make_unique<VispPhotometricLaw>(t, pixel_um, set.visp_lambda);
    case Method::photometric:
      return std::make_unique<experiments::PhotometricLaw>(t, control::PhotometricOptions{});
    case Method::fourier:
      return std::make_unique<experiments::FourierLaw>(t);
  }
  return nullptr;
}

/// One run on a fresh rig: teach at the condition's desired voltages, go to the start (the
/// condition's start voltages, or I*'s position plus `offset_px` of image motion through the
/// calibrated cVp and the PI inverse), servo back.
RunResult run(Method m, const Condition& c, const experiments::HysteresisResult& hyst,
              std::uint64_t seed, const Vector2d* offset_px, const Settings& set,
              std::ofstream& log, const std::string& label) {
  experiments::ServoRig rig(c.mag, c.dwell_ns, seed, c.jitter_px_rms);
  experiments::Positioner pos(rig, hyst);
  const Taught t = experiments::teach(pos, c);
  if (offset_px)
    pos.move_to_um(t.d_star_um + t.calib.stage_um(*offset_px));
  else
    pos.set_v(c.start_v);
  auto law = make_law(m, t, rig.pixel_um(), set);
  control::ConvergenceOptions co;
  co.threshold_px = threshold_px(m);
  co.max_iterations = set.max_iterations;
  co.max_error_px = 400;
  return experiments::servo_loop(pos, c, t, *law, co, log,
                                 fmt::format("{},{},{}", label, method_name(m), seed));
}

bool converged(const RunResult& r, const Settings& set) {
  return r.state == "converged" && r.err_px < set.success_px;
}

/// Means over a set of runs of one law.
struct Stats {
  int runs = 0, ok = 0;
  double iters = 0, ex = 0, ey = 0, epx = 0, worst = 0;  ///< over the converged runs
  std::vector<double> cpu_ms, wall_ms;                   ///< every law step of every run
  std::string states;
  void add(const RunResult& r, const Settings& set) {
    ++runs;
    cpu_ms.insert(cpu_ms.end(), r.cpu_ms.begin(), r.cpu_ms.end());
    wall_ms.insert(wall_ms.end(), r.wall_ms.begin(), r.wall_ms.end());
    if (states.find(r.state) == std::string::npos) states += (states.empty() ? "" : ", ") + r.state;
    if (!converged(r, set)) return;
    ++ok;
    iters += r.iterations;
    ex += r.err_um.x();
    ey += r.err_um.y();
    epx += r.err_px;
    worst = std::max(worst, r.err_px);
  }
  double mean(double sum) const { return ok > 0 ? sum / ok : NAN; }
  static double mean_of(const std::vector<double>& v) {
    return v.empty() ? NAN : std::accumulate(v.begin(), v.end(), 0.0) / v.size();
  }
  static double median_of(std::vector<double> v) {
    if (v.empty()) return NAN;
    std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
    return v[v.size() / 2];
  }
};

std::string fmt_or_dash(double v, const char* spec = "{:.3f}") {
  return std::isfinite(v) ? fmt::format(fmt::runtime(spec), v) : std::string("-");
}

struct Options {
  std::string out = "docs/results";
  bool quick = false, smoke = false;
  int seeds = 0, directions = 0;
  std::vector<double> offsets;
  double expect_converge_px = 0;
  double sweep_step_v = 1.0;
  int operators = 32;
};

struct Ladder {
  std::vector<double> offsets;
  int directions = 8;
  /// [method][rung]: the rung's stats; runs = 0 when the rung was not run.
  std::vector<std::vector<Stats>> rungs;
  std::vector<Stats> all;  ///< per method over every ladder run
};

/// The convergence domain: the largest rung up to which every run of every rung converged.
double domain_px(const Ladder& l, std::size_t m) {
  double d = 0;
  for (std::size_t i = 0; i < l.offsets.size(); ++i) {
    const Stats& s = l.rungs[m][i];
    if (s.runs == 0 || s.ok < s.runs) break;
    d = l.offsets[i];
  }
  return d;
}

Ladder run_ladder(const Condition& c, const experiments::HysteresisResult& hyst, const Options& opt,
                  const Settings& set, std::ofstream& log) {
  Ladder l;
  l.offsets = opt.offsets;
  l.directions = opt.directions;
  l.rungs.assign(std::size(kMethods), std::vector<Stats>(l.offsets.size()));
  l.all.assign(std::size(kMethods), Stats{});
  for (std::size_t m = 0; m < std::size(kMethods); ++m) {
    for (std::size_t i = 0; i < l.offsets.size(); ++i) {
      // Stop climbing once a rung converged nowhere: higher ones start farther out.
      if (i > 0 && l.rungs[m][i - 1].ok == 0) break;
      for (int j = 0; j < l.directions; ++j) {
        const double a = 2 * M_PI * j / l.directions;
        const Vector2d off = l.offsets[i] * Vector2d(std::cos(a), std::sin(a));
        const auto seed = 100 + static_cast<std::uint64_t>(j);
        const auto r = run(kMethods[m], c, hyst, seed, &off, set, log,
                           fmt::format("offset {} px direction {}", l.offsets[i], j));
        l.rungs[m][i].add(r, set);
        l.all[m].add(r, set);
        fmt::print("{} / {:.0f} px / dir {}: start {:.1f} px, {:.3f} px, {} iterations, {}\n",
                   method_name(kMethods[m]), l.offsets[i], j, r.start_px.norm(), r.err_px,
                   r.iterations, r.state);
      }
    }
  }
  return l;
}

/// Table 5.3's start: every run's iterations and true final error (a law that stopped far from
/// I* shows it here), and how many converged.
std::string thesis_start_table(const std::vector<std::vector<RunResult>>& runs, const Settings& set,
                               double start_px) {
  std::ostringstream md;
  md << fmt::format(
            "From table 5.3's start (-19, -19 V, {:.0f} px from I* by truth), {} seed(s) from 100 "
            "per law: the semservo runs are those of table 5.3's *optimal speed* rows, run again; "
            "iterations and true final error of every run (mean, worst in brackets):\n\n",
            start_px, runs.empty() ? 0 : runs[0].size())
     << "| law | converged | iterations | x (um) | y (um) | error (px) | stop |\n"
        "|---|---|---|---|---|---|---|\n";
  for (std::size_t m = 0; m < std::size(kMethods); ++m) {
    Stats ok;
    double it = 0, ex = 0, ey = 0, epx = 0, worst = 0;
    for (const auto& r : runs[m]) {
      ok.add(r, set);
      it += r.iterations;
      ex += r.err_um.x();
      ey += r.err_um.y();
      epx += r.err_px;
      worst = std::max(worst, r.err_px);
    }
    const double n = static_cast<double>(std::max<std::size_t>(runs[m].size(), 1));
    md << fmt::format("| {} | {}/{} | {:.1f} | {:.3f} | {:.3f} | {:.3f} ({:.3f}) | {} |\n",
                      method_name(kMethods[m]), ok.ok, ok.runs, it / n, ex / n, ey / n, epx / n,
                      worst, ok.states);
  }
  return md.str();
}

std::string ladder_table(const Ladder& l) {
  std::ostringstream md;
  md << "| start offset (px) |";
  for (Method m : kMethods) md << " " << method_name(m) << " |";
  md << "\n|---|";
  for (std::size_t m = 0; m < std::size(kMethods); ++m) md << "---|";
  md << "\n";
  for (std::size_t i = 0; i < l.offsets.size(); ++i) {
    md << fmt::format("| {:g} |", l.offsets[i]);
    for (std::size_t m = 0; m < std::size(kMethods); ++m) {
      const Stats& s = l.rungs[m][i];
      if (s.runs == 0)
        md << " not run |";
      else
        md << fmt::format(" {}/{} ({} it, {} px) |", s.ok, s.runs,
                          fmt_or_dash(s.mean(s.iters), "{:.1f}"), fmt_or_dash(s.mean(s.epx)));
    }
    md << "\n";
  }
  return md.str();
}

std::string summary_table(const Ladder& l) {
  std::ostringstream md;
  md << "| law | convergence domain (px) | iterations | x (um) | y (um) | error (px) | CPU per "
        "iteration (ms, mean / median) | wall per iteration (ms, mean) |\n"
        "|---|---|---|---|---|---|---|---|\n";
  for (std::size_t m = 0; m < std::size(kMethods); ++m) {
    const Stats& s = l.all[m];
    const double d = domain_px(l, m);
    const bool top = !l.offsets.empty() && d == l.offsets.back();
    md << fmt::format(
        "| {} | {}{:g}{} | {} | {} | {} | {} ({}) | {} / {} | {} |\n", method_name(kMethods[m]),
        top ? ">= " : "", d, top ? " (the top)" : "", fmt_or_dash(s.mean(s.iters), "{:.1f}"),
        fmt_or_dash(s.mean(s.ex)), fmt_or_dash(s.mean(s.ey)), fmt_or_dash(s.mean(s.epx)),
        fmt_or_dash(s.ok ? s.worst : NAN), fmt_or_dash(Stats::mean_of(s.cpu_ms), "{:.2f}"),
        fmt_or_dash(Stats::median_of(s.cpu_ms), "{:.2f}"),
        fmt_or_dash(Stats::mean_of(s.wall_ms), "{:.2f}"));
  }
  return md.str();
}

std::string command_line(const Options& o) {
  std::string cmd = "build/tools/experiments/visp_servo_experiment --out docs/results";
  if (o.smoke) return cmd + " --smoke";
  if (o.quick) cmd += " --quick";
  return cmd;
}

/// The section "Beside ViSP": the set-up, the mapping to ViSP's camera, the tables and the
/// reading, from the runs' figures.
std::string section_text(const Options& o, const Settings& set,
                         const std::vector<std::vector<RunResult>>& start, double start_px,
                         const Ladder& ladder, double secs, double cpu_s) {
  std::ostringstream md;
  md << kHeading << "\n\n"
     << "ViSP " << experiments::VispPhotometric::version()
     << "'s photometric visual servo (`vpFeatureLuminance` with `vpServo`) on the plant of the "
        "table above: the same simulated piezo stage behind the NV 40/3 driver, pseudo-terminal "
        "and fake amplifier, with its hysteresis and creep compensated by the same "
        "Prandtl-Ishlinskii inverse identified from images"
     << (o.smoke ? fmt::format(" (here from a coarse {:g} V sweep)", o.sweep_step_v) : "")
     << ", the same teach by showing at the *optimal speed* condition (300x, 720 ns, microparts, "
        "512x512 8-bit frames, drift off), cVp calibrated there by +-5 um moves, the same seeds "
        "and every frame the simulator's at that operating point. Each law gets the same loop "
        "(`servo_rig.hpp`: fresh frame, law, eq. 5.27, PI inverse, at most "
     << set.max_iterations
     << " iterations, `ConvergenceMonitor` with each law's threshold: 0.2 px for both "
        "photometric laws, whose estimate is the Gauss-Newton step, 0.1 px for Fourier). A run "
        "counts as converged when its law stops on convergence and the true final error is below "
     << set.success_px << " px.\n\n"
     << "Mapping to ViSP's camera model. The SEM at these magnifications projects in parallel: a "
        "specimen point X um from the axis lies at u = u0 + X / p (p the pixel size). "
        "`vpFeatureLuminance` gets a camera with px = py = 1 / p (px per um), the principal "
        "point at the image centre and depth Z = 1 at every pixel, so its normalised coordinates "
        "are specimen micrometres and its translational columns Ix / Z, Iy / Z are exactly the "
        "parallel-projection interaction of an in-plane translation (eq. 5.22 with 1/Z replaced "
        "by the pixel size). The columns a parallel projection has not (vz, a zoom about the "
        "centre; wx, wy, perspective tilts) and wz (this stage does not rotate, nor does the "
        "semservo experiment) are removed by the robot Jacobian: the stage is a two-joint robot "
        "(`vpServo::EYEINHAND_L_cVe_eJe`, cVe = identity, eJe = -cVp / f in the vx, vy rows and "
        "0 elsewhere, with cVp the calibrated px/um matrix the semservo laws are given), because "
        "a camera moving by v um sees the content move by -f v px and the stage moving by d um "
        "moves it by cVp d px. `vpServo`'s pseudo-inverse law then returns the stage "
        "displacement q = -lambda (L eJe)^+ (I - I*), the Gauss-Newton step of the cost e'e, "
        "with L computed at I* (`vpServo::DESIRED`, as ViSP's photometric example) and lambda = "
     << set.visp_lambda
     << " (one iteration is one move). ViSP's feature uses the raw intensities of the frame "
        "less a 10 px border and its 7-tap derivative filter; semservo's photometric law "
        "normalises, smooths coarse to fine (sigma 32 -> 1 px) and damps (Levenberg-Marquardt, "
        "trust region); the Fourier law registers by phase correlation.\n\n";
  if (!o.smoke) md << thesis_start_table(start, set, start_px) << "\n";
  md << fmt::format(
            "Convergence domain: the stage starts at I*'s position plus an image offset r "
            "(commanded through cVp and the PI inverse; the true start is up to a few tenths of "
            "a px off) in {} directions 360/{} deg apart, seed 100 + direction; per offset the "
            "runs that converged, and over those the mean iterations and true final error. A "
            "law's higher offsets are not run once one converged nowhere.\n\n",
            ladder.directions, ladder.directions)
     << ladder_table(ladder) << "\n"
     << "Summary over every run of the domain search: the convergence domain is the largest "
        "offset up to which every run converged; iterations and final error (mean, worst in "
        "brackets) over the converged runs; time of one law step (frame in, displacement out: "
        "ViSP's image conversion, `buildFrom` and `computeControlLaw`; semservo's `step`, with "
        "the phase correlation for Fourier), process CPU time with OpenCV pinned to one thread, "
        "over every iteration of every run.\n\n"
     << summary_table(ladder) << "\n";
  // Which law leads on each measure, from the figures above (every law on a tie).
  const auto best = [&](auto&& value, bool lower) {
    double b = NAN;
    for (std::size_t m = 0; m < std::size(kMethods); ++m) {
      const double v = value(m);
      if (std::isfinite(v) && (!std::isfinite(b) || (lower ? v < b : v > b))) b = v;
    }
    std::string names;
    for (std::size_t m = 0; m < std::size(kMethods); ++m)
      if (value(m) == b)
        names += (names.empty() ? "" : " and ") + std::string(method_name(kMethods[m]));
    return names.empty() ? std::string("none measured") : names;
  };
  const auto& all = ladder.all;
  std::string fewest;
  for (std::size_t i = 0; i < ladder.offsets.size(); ++i) {
    const auto iters = [&](std::size_t m) {
      const Stats& st = ladder.rungs[m][i];
      return st.ok == st.runs ? st.mean(st.iters) : NAN;  // only laws that converged every run
    };
    fewest += fmt::format("{}{:g} px {}", fewest.empty() ? "" : "; ", ladder.offsets[i],
                          best(iters, true));
  }
  md << "Best on each measure, in this run: convergence domain "
     << best([&](std::size_t m) { return domain_px(ladder, m); }, false) << "; iterations "
     << best([&](std::size_t m) { return all[m].mean(all[m].iters); }, true) << "; final error "
     << best([&](std::size_t m) { return all[m].mean(all[m].epx); }, true) << "; CPU per iteration "
     << best([&](std::size_t m) { return Stats::mean_of(all[m].cpu_ms); }, true)
     << ". Fewest iterations from each start offset, among the laws that converged from every "
        "direction there: "
     << fewest << ".\n\n"
     << "Reading. ViSP's law is the textbook photometric servo: raw intensities, the gradient "
        "of I* and the Gauss-Newton step. Where its linearisation holds, starts within a few "
        "pixels (about the size of the specimen's finest structure), it is a sound servo, and "
        "the line above says at which offsets it needs the fewest iterations. It has no way to "
        "see farther: with no smoothing and no coarse-to-fine levels its cost has no slope once "
        "I and I* share no structure at the pixel scale, the Gauss-Newton step vanishes and the "
        "convergence test, which reads that step, stops it where it is (the *converged* stops "
        "far from I* by truth in the tables). On these frames (SNR about -2 dB) the noise of the "
        "unsmoothed gradients also enters L'L at I* and shortens every step, so the 0.2 px test "
        "on the step is met with a larger true residual than semservo's. semservo's "
        "photometric law normalises, smooths coarse to fine, damps and bounds its steps; its "
        "Fourier law registers the whole frame. ViSP's step is the costlier one here: at every "
        "iteration `vpServo` forms the task Jacobian L cVe eJe from the N x 6 interaction matrix "
        "(N = 492 x 492 pixels) and pseudo-inverts it by SVD, even with L fixed at I*. Beyond "
        "the smallest starts, where ViSP is ahead lies outside what this experiment measures: "
        "one `vpServo` task stacks "
        "any features with their full 6-DOF interaction matrices (rotation about the optical "
        "axis, zoom, perspective) and maps them to any robot through cVe and eJe, with adaptive "
        "gains and task sequencing, where semservo's laws are written for this stage's x and y "
        "(and a rotation for the Fourier law). Wall times are of this shared machine under "
        "load "
     <<
      [] {
        double l[1] = {NAN};
        return getloadavg(l, 1) == 1 ? fmt::format("(load average {:.1f} at the end)", l[0])
                                     : std::string("(load average unknown)");
      }()
     << "; the CPU times are the figures to compare.\n\n"
     << fmt::format(
            "Reproduce with `{}` (or `./run experiments`); it replaces this section of "
            "servo.md. Per-iteration log: `servo_visp_iterations.csv`. Run time {:.0f} s "
            "({:.0f} s CPU).\n",
            command_line(o), secs, cpu_s);
  return md.str();
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"ViSP's photometric visual servo beside semservo's laws on the simulated SEM"};
  Options o;
  std::string offsets;
  app.add_option("--out", o.out, "directory of servo.md (its section 'Beside ViSP' is replaced)");
  app.add_flag("--quick", o.quick, "fewer seeds and offsets");
  app.add_flag(
      "--smoke", o.smoke,
      "a tiny run for the test suite: coarse hysteresis sweep, one offset, two directions");
  app.add_option("--seeds", o.seeds, "seeds from table 5.3's start (default 3, quick 1)");
  app.add_option("--offsets", offsets, "start offsets of the domain search, px, comma-separated");
  app.add_option("--directions", o.directions, "directions per offset (default 8)");
  app.add_option("--expect-converge-px", o.expect_converge_px,
                 "fail unless every law converges from every start up to this offset");
  CLI11_PARSE(app, argc, argv);
  cv::setNumThreads(1);  // one core for every law, OpenCV included
  if (o.seeds <= 0) o.seeds = o.quick ? 1 : 3;
  if (o.directions <= 0) o.directions = o.smoke ? 2 : o.quick ? 4 : 8;
  if (!offsets.empty()) {
    std::stringstream ss(offsets);
    for (std::string tok; std::getline(ss, tok, ',');) o.offsets.push_back(std::stod(tok));
  } else if (o.smoke) {
    o.offsets = {2};
  } else if (o.quick) {
    o.offsets = {2, 8, 24};
  } else {
    o.offsets = {1, 2, 4, 8, 12, 16, 24, 32, 48};
  }
  for (double v : o.offsets)
    if (!(v > 0) || v > 100) {
      fmt::print(stderr, "visp_servo_experiment: offset {} px outside (0, 100]\n", v);
      return 2;
    }
  if (o.smoke) {
    o.sweep_step_v = 8.0;  // 2 x 33 frames instead of 2 x 259
    o.operators = 12;
  }
  std::filesystem::create_directories(o.out);
  const Settings set;
  const auto t0 = std::chrono::steady_clock::now();
  const double cpu0 = experiments::process_cpu_s();
  const auto hyst = experiments::identify_hysteresis(o.sweep_step_v, o.operators);
  const Condition c{"optimal speed (300x, 720 ns)", 300, 720, {50, 60}, {-19, -19}, false};
  std::ofstream log(o.out + "/servo_visp_iterations.csv");
  log << "run,method,seed,iteration,frame,vx_v,vy_v,estimated_error_px,gain,snr_db\n";

  std::vector<std::vector<RunResult>> start(std::size(kMethods));
  double start_px = NAN;
  if (!o.smoke) {
    for (std::size_t m = 0; m < std::size(kMethods); ++m)
      for (int s = 0; s < o.seeds; ++s) {
        const auto r = run(kMethods[m], c, hyst, 100 + static_cast<std::uint64_t>(s), nullptr, set,
                           log, "table 5.3 start");
        start[m].push_back(r);
        start_px = r.start_px.norm();
        fmt::print("{} / table 5.3 start / seed {}: {:.3f} px, {} iterations, {}\n",
                   method_name(kMethods[m]), s, r.err_px, r.iterations, r.state);
      }
  }
  const Ladder ladder = run_ladder(c, hyst, o, set, log);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const double cpu_s = experiments::process_cpu_s() - cpu0;

  const std::string text = section_text(o, set, start, start_px, ladder, secs, cpu_s);
  experiments::replace_doc_section(o.out + "/servo.md", kHeading, text);
  fmt::print("wrote the section '{}' of {}/servo.md ({:.0f} s)\n", kHeading, o.out, secs);

  // The ViSP row must have been measured: every run gave law steps with a time and an error.
  const Stats& v = ladder.all[0];
  if (v.runs == 0 || v.cpu_ms.empty() || !std::isfinite(Stats::mean_of(v.cpu_ms))) {
    fmt::print(stderr, "visp_servo_experiment: the ViSP row could not be measured\n");
    return 1;
  }
  if (o.expect_converge_px > 0) {
    for (std::size_t m = 0; m < std::size(kMethods); ++m)
      if (domain_px(ladder, m) < o.expect_converge_px) {
        fmt::print(stderr,
                   "visp_servo_experiment: {} converged only up to {:g} px, expected {:g} px\n",
                   method_name(kMethods[m]), domain_px(ladder, m), o.expect_converge_px);
        return 3;
      }
  }
  return 0;
}
