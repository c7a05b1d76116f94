// autofocus, depth and shape-from-focus (thesis chapter 4): the autofocus laws of
// semservo::control driven frame by frame through the image server, per-region depth from
// focus (section 4.2) and shape from focus (section 4.3, algorithm 2).
#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>
#include <optional>
#include <sstream>

#include <fmt/format.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/control/autofocus.hpp"
#include "semservo/core/focus_curve.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/io/ply.hpp"
#include "semservo/io/rect.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/depth_from_focus.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

/// Scan settings the task changes while searching; restored when the run ends.
struct ScanSettings {
  std::map<std::string, double> values;
  static ScanSettings read(FrameSource& src) {
    ScanSettings s;
    for (const char* n : {"scan_x", "scan_y", "scan_w", "scan_h", "dwell_ns"}) {
      auto v = src.get_param(n);
      if (v) s.values[n] = *v;
    }
    return s;
  }
};

/// Restores the user's scan settings when it goes out of scope.
class ScanRestorer {
 public:
  ScanRestorer(TaskContext& ctx, ScanSettings saved) : ctx_(ctx), saved_(std::move(saved)) {}
  ~ScanRestorer() { restore(); }
  void restore() {
    if (done_) return;
    done_ = true;
    // Area first with the size set to 0 so the offsets are always valid.
    for (const char* n : {"scan_w", "scan_h", "scan_x", "scan_y", "dwell_ns"}) {
      auto it = saved_.values.find(n);
      if (it != saved_.values.end()) (void)ctx_.set_param(n, it->second);
    }
  }

 private:
  TaskContext& ctx_;
  ScanSettings saved_;
  bool done_ = false;
};

/// What one autofocus run needs.
struct FocusRunOptions {
  control::AutofocusMethod method = control::AutofocusMethod::bracket_fit;
  vision::SharpnessFunction function = vision::SharpnessFunction::normalized_variance;
  cv::Rect roi;                   ///< full-frame pixels; empty = whole image
  bool reduced_area = true;       ///< search frames scan only the ROI (or the central half)
  double search_dwell_ns = kNaN;  ///< NaN: half the user's dwell (not below 50 ns)
  int min_step = 573, max_step = 1218;
  int max_frames = 0;  ///< 0: the law's own budget
  double curve_z0_mm = 10;
  std::chrono::milliseconds timeout{5000};
  std::string label;  ///< prefix of the progress metrics ("" or "region1_")
};

struct FocusRunOutcome {
  control::AutofocusResult result;
  int frames = 0;
  double sim_span_s = 0;   ///< first used frame's scan start -> last used frame's scan end
  double scan_time_s = 0;  ///< sum of the used frames' scan durations
  double wall_s = 0;
  double best_snr_db = -INFINITY;
  std::string gate_reason;  ///< the quality gate's reason on the last rejected frame
  int gate_passed = 0;      ///< frames the quality gate passed
  core::FramePtr last_frame;
  std::string verification;  ///< how the result was checked (on success)
  double final_sharpness = kNaN, final_structure_sigma = kNaN;
  int bracket_steps = 0;      ///< the verified peak lies within this many steps of the result
  double start_wd_mm = kNaN;  ///< lens setting at the start, restored unless the result verified
};

/// A frame scored in normal mode (full scan area, the user's dwell, the ROI).
struct ScoredFrame {
  int step = 0;
  double sharpness = 0;
  double mean = 0;  ///< grey levels
  QualityVerdict verdict;
  core::FramePtr frame;
};

/// Puts the lens back where the run found it unless the run verified its result.
class FocusRestorer {
 public:
  FocusRestorer(TaskContext& ctx, double wd_mm) : ctx_(ctx), wd_mm_(wd_mm) {}
  ~FocusRestorer() {
    if (!keep_ && std::isfinite(wd_mm_)) (void)ctx_.set_param("wd_mm", wd_mm_);
  }
  void keep() { keep_ = true; }

 private:
  TaskContext& ctx_;
  double wd_mm_;
  bool keep_ = false;
};

/// Brightness and contrast as the image server reports them.
std::pair<double, double> detector_settings(FrameSource& src) {
  return {src.get_param("brightness").value_or(kNaN), src.get_param("contrast").value_or(kNaN)};
}

double mean_grey(const cv::Mat& m) { return cv::mean(m)[0]; }
double full_scale(const cv::Mat& m) { return m.depth() == CV_8U ? 255.0 : 65535.0; }

/// Checks a converged result F before it is reported (docs/tasks.md, "How a result is
/// verified"): fresh normal-mode frames at F - d and F + d, then at F itself, d = 2 and doubled
/// (up to kMaxBracketSteps) while a neighbour scores within kBracketMargin of F (a peak broader
/// than 2 steps, at low magnification). The result stands when the frame at F holds structure
/// (the quality gate), is sharper than both neighbours by kBracketMargin (a peak lies within d
/// steps of F), is not beaten by any frame the run scanned 2 or more steps away, and the detector
/// stayed put (the mean grey level of the frames at and around F within kLevelTolerance of full
/// scale). A neighbour sharper than F by kBracketMargin moves F there (at most kMaxClimbMoves
/// times; `f` returns the verified step). Returns the reason when it does not verify; `error`
/// carries a failed scan.
constexpr double kBracketMargin = 0.02;
constexpr int kMaxBracketSteps = 32;
constexpr int kMaxClimbMoves = 3;
constexpr double kBeatenTolerance = 0.9;
constexpr double kLevelTolerance = 0.05;
std::string verify_focus(const std::function<core::Result<ScoredFrame>(int)>& scan_at,
                         const FocusRunOptions& o, int& f, const std::vector<ScoredFrame>& seen,
                         FocusRunOutcome& out, std::string& error) {
  std::optional<ScoredFrame> lo, hi, at;
  int d = 2, moves = 0;
  for (;;) {
    if (d > kMaxBracketSteps) {
      return fmt::format(
          "no peak at step {}: steps {} and {} score within {:.0f} % of it ({:.4g}, {:.4g}, "
          "{:.4g})",
          f, lo->step, hi->step, 100 * kBracketMargin, lo->sharpness, at->sharpness, hi->sharpness);
    }
    if (f - d < o.min_step || f + d > o.max_step) {
      return fmt::format(
          "the sharpest focus, step {}, lies within {} steps of the end of the searched range "
          "{}..{}: no "
          "peak is bracketed (widen min_step/max_step)",
          f, d, o.min_step, o.max_step);
    }
    for (int s : {f - d, f + d, f}) {
      auto r = scan_at(s);
      if (!r) {
        error = r.error().message();
        return error;
      }
      (s < f ? lo : s > f ? hi : at) = *r;
    }
    out.last_frame = at->frame;
    out.final_sharpness = at->sharpness;
    out.final_structure_sigma = at->verdict.structure_sigma;
    if (!at->verdict.passed)
      return "the frame at the result fails the quality gate: " + at->verdict.reason;
    bool flat = false;
    const ScoredFrame* uphill = nullptr;
    for (const ScoredFrame* n : {&*lo, &*hi}) {
      if (n->sharpness > (1 + kBracketMargin) * at->sharpness &&
          (!uphill || n->sharpness > uphill->sharpness))
        uphill = n;
      if (!(at->sharpness > (1 + kBracketMargin) * n->sharpness)) flat = true;
    }
    if (uphill) {
      // A neighbour is sharper: the law stopped on a flank (a broad or noisy peak). Climb to it
      // and bracket again, a few times at most.
      if (++moves > kMaxClimbMoves) {
        return fmt::format(
            "no peak at step {} ({:.4g}): step {} scores {:.4g} (after {} moves uphill)", f,
            at->sharpness, uphill->step, uphill->sharpness, kMaxClimbMoves);
      }
      f = uphill->step;
      d = 2;
      continue;
    }
    if (!flat) break;
    d *= 2;
  }
  const ScoredFrame* beaten = nullptr;
  for (const auto& s : seen)
    if (std::abs(s.step - f) >= 2 && s.sharpness * kBeatenTolerance > at->sharpness &&
        (!beaten || s.sharpness > beaten->sharpness))
      beaten = &s;
  if (beaten) {
    return fmt::format(
        "step {} scores {:.4g}, but frame {} at step {} scored {:.4g}: the result is not the "
        "sharpest focus seen "
        "(was the image changed during the run?)",
        f, at->sharpness, beaten->frame->header.sequence, beaten->step, beaten->sharpness);
  }
  const double tol = kLevelTolerance * full_scale(at->frame->image);
  std::vector<const ScoredFrame*> near{&*lo, &*hi};
  for (const auto& s : seen)
    if (s.step == f) near.push_back(&s);
  for (const ScoredFrame* n : near) {
    if (std::abs(n->mean - at->mean) > tol) {
      return fmt::format(
          "the image level moved from {:.1f} (frame {}, step {}) to {:.1f} grey (frame {}, step "
          "{}): brightness "
          "or contrast did not stay put during the run",
          n->mean, n->frame->header.sequence, n->step, at->mean, at->frame->header.sequence,
          at->step);
    }
  }
  out.bracket_steps = d;
  out.verification = fmt::format(
      "peak at step {} ({:.4g}) over steps {} ({:.4g}) and {} ({:.4g}); structure {:.0f} sigma", f,
      at->sharpness, lo->step, lo->sharpness, hi->step, hi->sharpness, at->verdict.structure_sigma);
  return {};
}

/// Runs one autofocus law against the image server. The ROI is applied in normal frames; a
/// search frame with a reduced area scans exactly the searched region. Restores scan settings.
core::Result<FocusRunOutcome> run_focus(TaskContext& ctx, const FocusRunOptions& o,
                                        std::uint32_t& iteration) {
  FrameSource& src = ctx.frames();
  const core::FocusCurve curve(o.curve_z0_mm);
  control::AutofocusCommonOptions common;
  common.min_step = o.min_step;
  common.max_step = o.max_step;
  common.wd_mm_of_step = [curve](double f) { return curve.wd_mm(f); };
  if (o.max_frames > 0) common.max_frames = o.max_frames;

  // A gate's SNR floor, where it has one, is the law's: a run whose every frame is below it
  // refuses. A run in which no frame passes the gate (no structure) refuses as well (below).
  auto first = ctx.next_frame(o.timeout);
  if (!first) return first.error();
  const QualityVerdict v0 = ctx.quality(**first);
  common.snr_floor_db = std::isfinite(v0.threshold_db) ? v0.threshold_db : vision::kSnrFloorDb;
  const int full_w = (*first)->header.width, full_h = (*first)->header.height;
  cv::Rect roi = o.roi;
  if (!roi.empty() && (roi & cv::Rect(0, 0, full_w, full_h)) != roi) {
    return Error(Errc::invalid_argument,
                 fmt::format("roi {},{},{},{} lies outside the {}x{} frame", roi.x, roi.y,
                             roi.width, roi.height, full_w, full_h));
  }
  const cv::Rect search_area =
      !roi.empty()
          ? roi
          : cv::Rect(full_w / 4, full_h / 4, std::max(8, full_w / 2), std::max(8, full_h / 2));

  auto law = control::make_autofocus_law(o.method, common);
  FocusRunOutcome out;
  out.start_wd_mm = src.get_param("wd_mm").value_or(kNaN);
  FocusRestorer focus_restorer(ctx,
                               out.start_wd_mm);  // declared first: runs after the scan restorer
  const auto detector0 = detector_settings(src);
  ScanRestorer restorer(ctx, ScanSettings::read(src));
  const double user_dwell = src.get_param("dwell_ns").value_or((*first)->header.dwell_ns);
  const double search_dwell = std::isnan(o.search_dwell_ns)
                                  ? std::max(50.0, std::round(user_dwell / 2))
                                  : o.search_dwell_ns;

  std::vector<ScoredFrame> normal_frames;  // every frame scored in normal mode
  const auto t0 = std::chrono::steady_clock::now();
  std::optional<control::ScanMode> mode;
  std::int64_t sim_t0 = -1, sim_t1 = 0;
  int last_step = -1;
  while (true) {
    if (auto st = ctx.check()) return st;
    control::FocusProposal prop = law->next();
    if (prop.status != control::AutofocusStatus::running) break;
    if (!mode || *mode != prop.scan_mode) {
      const bool search = prop.scan_mode == control::ScanMode::search;
      if (search && o.reduced_area) {
        for (auto [n, val] : {std::pair{"scan_w", 0.0},
                              {"scan_h", 0.0},
                              {"scan_x", double(search_area.x)},
                              {"scan_y", double(search_area.y)},
                              {"scan_w", double(search_area.width)},
                              {"scan_h", double(search_area.height)}}) {
          auto r = ctx.set_param(n, val);
          if (!r)
            return Error(r.error().code, "cannot set the search scan area: " + r.error().message());
        }
      } else if (!search && o.reduced_area && mode) {
        for (auto [n, val] :
             {std::pair{"scan_w", 0.0}, {"scan_h", 0.0}, {"scan_x", 0.0}, {"scan_y", 0.0}}) {
          auto r = ctx.set_param(n, val);
          if (!r)
            return Error(r.error().code, "cannot restore the scan area: " + r.error().message());
        }
      }
      auto r = ctx.set_param("dwell_ns", search ? search_dwell : user_dwell);
      if (!r) return Error(r.error().code, "cannot set the dwell time: " + r.error().message());
      mode = prop.scan_mode;
    }
    auto change = ctx.set_param("focus_step", prop.focus_step);
    if (!change)
      return Error(change.error().code, "cannot set the focus step: " + change.error().message());
    // next_frame() only returns frames scanned after the change took effect; check it anyway.
    core::FramePtr frame;
    while (true) {
      auto f = ctx.next_frame(o.timeout);
      if (!f) return f.error();
      if ((*f)->header.sequence >= change->effective_from_sequence &&
          (*f)->header.focus_step == prop.focus_step) {
        frame = *f;
        break;
      }
    }
    const core::Frame& fr = *frame;
    const bool search = prop.scan_mode == control::ScanMode::search;
    cv::Rect score_roi;
    if (!search || !o.reduced_area) {
      score_roi = (search && !o.reduced_area) ? search_area : roi;
    }
    if (!score_roi.empty() &&
        (score_roi & cv::Rect(0, 0, fr.image.cols, fr.image.rows)) != score_roi)
      score_roi = {};
    const double s = vision::sharpness(fr.image, o.function, score_roi);
    const QualityVerdict qv = ctx.quality(fr);
    if (!qv.passed)
      out.gate_reason = qv.reason;
    else
      ++out.gate_passed;
    out.best_snr_db = std::max(out.best_snr_db, qv.snr_db);
    law->observe(prop.focus_step, s, qv.snr_db);
    ++out.frames;
    if (sim_t0 < 0) sim_t0 = fr.header.scan_start_ns;
    sim_t1 = fr.header.scan_end_ns;
    out.scan_time_s += 1e-9 * static_cast<double>(fr.header.scan_end_ns - fr.header.scan_start_ns);
    out.last_frame = frame;
    last_step = prop.focus_step;
    if (!search) normal_frames.push_back({prop.focus_step, s, mean_grey(fr.image), qv, frame});
    Progress p;
    p.iteration = ++iteration;
    p.frame_sequence = fr.header.sequence;
    p.metrics = {{o.label + "focus_step", double(prop.focus_step)},
                 {o.label + "sharpness", s},
                 {o.label + "snr_db", qv.snr_db},
                 {"search_frame", search ? 1.0 : 0.0}};
    p.message = fmt::format("{}focus step {}: {} {:.5g}{}", o.label, prop.focus_step,
                            to_string(o.function), s, qv.passed ? "" : " (below the quality gate)");
    ctx.progress(p);
  }
  restorer.restore();
  out.result = law->result();
  if (out.gate_passed == 0 && out.frames > 0) {
    out.result.status = control::AutofocusStatus::failed;
    out.result.focus_step = -1;
    out.result.reason = fmt::format("none of the {} frames passed the quality gate", out.frames);
  }
  (void)last_step;
  if (out.result.status == control::AutofocusStatus::converged) {
    // Verification frames: normal mode (the scan restorer above put back the user's area and
    // dwell), scored like the law's normal frames.
    auto scan_at = [&](int step) -> core::Result<ScoredFrame> {
      if (auto st = ctx.check()) return st;
      auto change = ctx.set_param("focus_step", step);
      if (!change)
        return Error(change.error().code, "cannot set the focus step: " + change.error().message());
      while (true) {
        auto f = ctx.next_frame(o.timeout);
        if (!f) return f.error();
        const core::Frame& fr = **f;
        if (fr.header.sequence < change->effective_from_sequence || fr.header.focus_step != step)
          continue;
        cv::Rect score_roi = roi;
        if (!score_roi.empty() &&
            (score_roi & cv::Rect(0, 0, fr.image.cols, fr.image.rows)) != score_roi)
          score_roi = {};
        ScoredFrame sf{step, vision::sharpness(fr.image, o.function, score_roi),
                       mean_grey(fr.image), ctx.quality(fr), *f};
        ++out.frames;
        out.scan_time_s +=
            1e-9 * static_cast<double>(fr.header.scan_end_ns - fr.header.scan_start_ns);
        sim_t1 = fr.header.scan_end_ns;
        Progress p;
        p.iteration = ++iteration;
        p.frame_sequence = fr.header.sequence;
        p.metrics = {{o.label + "focus_step", double(step)},
                     {o.label + "sharpness", sf.sharpness},
                     {o.label + "snr_db", sf.verdict.snr_db},
                     {"search_frame", 0.0}};
        p.message = fmt::format("{}verify focus step {}: {} {:.5g}", o.label, step,
                                to_string(o.function), sf.sharpness);
        ctx.progress(p);
        return sf;
      }
    };
    std::string error;
    const int law_step = out.result.focus_step;
    int step = law_step;
    const std::string why = verify_focus(scan_at, o, step, normal_frames, out, error);
    if (!error.empty()) {
      if (auto st = ctx.check()) return st;
      return Error(Errc::unavailable, "autofocus verification: " + error);
    }
    const auto detector1 = detector_settings(src);
    std::string changed;
    if (detector1 != detector0 && !(std::isnan(detector0.first) && std::isnan(detector1.first))) {
      changed = fmt::format("brightness/contrast changed from {}/{} % to {}/{} % during the run",
                            detector0.first, detector0.second, detector1.first, detector1.second);
    }
    const std::string fail = !why.empty() ? why : changed;
    if (!fail.empty()) {
      out.result.status = control::AutofocusStatus::failed;
      out.result.reason = fmt::format("the result, step {}, did not verify: {}", law_step, fail);
      out.result.focus_step = -1;
    } else {
      if (step != law_step) {
        out.verification += fmt::format(" (the law stopped at {})", law_step);
        out.result.focus_step = step;
        out.result.wd_mm = curve.wd_mm(step);
      }
      focus_restorer.keep();
    }
  }
  out.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  out.sim_span_s = sim_t0 >= 0 ? 1e-9 * static_cast<double>(sim_t1 - sim_t0) : 0;
  if (out.result.status != control::AutofocusStatus::converged && out.last_frame) {
    const auto clip = vision::clipped_fraction(out.last_frame->image);
    if (clip.total() > 0.25) {
      out.result.reason += fmt::format(
          "; {:.0f} % of the last frame's pixels are clipped (black {:.0f} %, white {:.0f} %) at "
          "brightness {} %, contrast {} %: bring the image inside the detector's range",
          100 * clip.total(), 100 * clip.black, 100 * clip.white, detector0.first,
          detector0.second);
    }
  }
  return out;
}

core::Result<FocusRunOptions> focus_options(const Params& p) {
  FocusRunOptions o;
  const std::string& m = p.text("method");
  o.method = m == "vs"       ? control::AutofocusMethod::visual_servo
             : m == "search" ? control::AutofocusMethod::search
                             : control::AutofocusMethod::bracket_fit;
  auto fn = vision::parse_sharpness_function(p.text("function"));
  if (!fn) {
    std::string names;
    for (auto f : vision::all_sharpness_functions())
      names += std::string(names.empty() ? "" : ", ") + std::string(vision::to_string(f));
    return Error(Errc::invalid_argument, fmt::format("unknown sharpness function '{}' (choose {})",
                                                     p.text("function"), names));
  }
  o.function = *fn;
  o.reduced_area = p.flag("reduced_area");
  o.search_dwell_ns = p.number("search_dwell_ns");
  o.min_step = static_cast<int>(p.integer("min_step"));
  o.max_step = static_cast<int>(p.integer("max_step"));
  if (o.min_step + 4 > o.max_step) {
    return Error(
        Errc::invalid_argument,
        fmt::format("min_step {} must be at least 4 below max_step {}", o.min_step, o.max_step));
  }
  o.max_frames = static_cast<int>(p.integer("max_frames"));
  o.curve_z0_mm = p.number("curve_z0_mm");
  o.timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
  return o;
}

std::vector<ParamSpec> focus_param_specs() {
  return {
      text_param("method", "bracket", {"bracket", "vs", "search"},
                 "bracket: coarse bracket + peak fit (<= 15 frames); vs: thesis visual-servo law; "
                 "search: thesis baseline"),
      text_param("function", "normalized_variance", {},
                 "sharpness function (semservo analyze sharpness lists them)"),
      flag_param("reduced_area", true, "scan only the ROI (or the central half) while searching"),
      number_param("search_dwell_ns", kNaN, 50, 1e6, "ns",
                   "dwell while searching (default: half the user's dwell)"),
      integer_param("min_step", 573, 0, 4095, "step", "lowest focus step searched"),
      integer_param("max_step", 1218, 0, 4095, "step", "highest focus step searched"),
      integer_param("max_frames", 0, 0, 10000, "", "frame budget (0: the method's own)"),
      number_param("curve_z0_mm", 10, 0.01, 1000, "mm", "curvature of the focus step -> WD curve"),
      integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame")};
}

core::Status focus_failure(const FocusRunOutcome& out) {
  const auto& r = out.result;
  if (r.status == control::AutofocusStatus::converged) return {};
  std::string reason = r.reason.empty() ? "autofocus did not converge" : r.reason;
  if (!out.gate_reason.empty()) reason += "; quality gate: " + out.gate_reason;
  return Error(Errc::failed_precondition, "autofocus refused: " + reason);
}

class AutofocusTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    auto o = focus_options(ctx.params());
    if (!o) return o.error();
    auto roi = io::parse_rect(ctx.params().text("roi"), "roi");
    if (!roi) return roi.error();
    o->roi = *roi;
    ctx.plot({"sharpness",
              "Sharpness vs focus step",
              "focus_step",
              {"sharpness"},
              "focus step",
              "sharpness",
              {}});
    std::uint32_t it = 0;
    auto out = run_focus(ctx, *o, it);
    if (!out) return out.error();
    const auto& r = out->result;
    ctx.result_metric("frames", out->frames);
    ctx.result_metric("wall_s", out->wall_s);
    ctx.result_metric("sim_time_s", out->sim_span_s);
    ctx.result_metric("scan_time_s", out->scan_time_s);
    ctx.result_metric("focus_step", r.focus_step);
    ctx.result_metric("wd_mm", r.wd_mm);
    ctx.result_metric("confidence", r.confidence);
    if (std::isfinite(r.step_sigma)) ctx.result_metric("step_sigma", r.step_sigma);
    ctx.result_metric("best_snr_db", out->best_snr_db);
    if (std::isfinite(out->final_sharpness))
      ctx.result_metric("final_sharpness", out->final_sharpness);
    if (std::isfinite(out->final_structure_sigma))
      ctx.result_metric("structure_sigma", out->final_structure_sigma);
    if (!out->verification.empty()) ctx.result_info("verification", out->verification);
    if (out->bracket_steps > 0) ctx.result_metric("bracket_steps", out->bracket_steps);
    ctx.result_info("method", ctx.params().text("method"));
    ctx.result_info("function", std::string(vision::to_string(o->function)));
    ctx.result_info("reason", r.reason);
    const bool ok = r.status == control::AutofocusStatus::converged;
    if (out->last_frame)
      (void)ctx.save_frame(ok ? "focused" : "last", *out->last_frame,
                           {{"focus_step", out->last_frame->header.focus_step}});
    return focus_failure(*out);
  }
};

// ---------------------------------------------------------------------------------------------

class DepthTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    auto o = focus_options(p);
    if (!o) return o.error();
    std::uint32_t it = 0;
    const core::FocusCurve curve(o->curve_z0_mm);

    // A sharp overview for the segmentation: autofocus on the whole field first.
    core::FramePtr overview;
    if (p.flag("prefocus")) {
      auto pre = run_focus(ctx, *o, it);
      if (!pre) return pre.error();
      if (auto st = focus_failure(*pre)) return st;
      overview = pre->last_frame;
    } else {
      auto f = ctx.next_frame(o->timeout);
      if (!f) return f.error();
      overview = *f;
    }
    const QualityVerdict qv = ctx.quality(*overview);
    if (!qv.passed)
      return Error(Errc::failed_precondition, "depth refused by the quality gate: " + qv.reason);
    (void)ctx.save_frame("overview", *overview);

    std::vector<cv::Rect> boxes;
    const std::string& mode = p.text("rois");
    const int min_area = static_cast<int>(p.integer("min_area_px"));
    if (mode == "user") {
      std::stringstream ss(p.text("user_rois"));
      std::string item;
      while (std::getline(ss, item, ';')) {
        auto r = io::parse_rect(item, "user_rois entry");
        if (!r) return r.error();
        boxes.push_back(*r);
      }
    } else {
      cv::Mat img8;
      if (overview->image.depth() == CV_16U)
        overview->image.convertTo(img8, CV_8U, 1.0 / 257);
      else
        img8 = overview->image;
      // The largest region whose inscribed box is big enough to focus on.
      auto add_boxes = [&](const std::vector<vision::RegionOfInterest>& regions, std::size_t upto) {
        for (const auto& r : regions) {
          if (boxes.size() >= upto) return;
          const cv::Rect b = vision::inscribed_box(r.mask);
          if (b.width >= 16 && b.height >= 16) boxes.push_back(b);
        }
      };
      if (mode == "watershed") {
        add_boxes(vision::rois_from_labels(vision::watershed_labels(img8), img8, min_area), 2);
      } else {
        // Thesis 4.2: the gripper and the part differ in brightness, so the two objects are one
        // region of each polarity: the largest above the threshold (below it with `dark`) and
        // the largest on the other side. Two regions of one polarity are most often two parts
        // of the same object (the two fingers of the gripper) at one height.
        const auto objects =
            vision::rois_from_threshold(img8, p.number("threshold"), p.flag("dark"), min_area);
        const auto others =
            vision::rois_from_threshold(img8, p.number("threshold"), !p.flag("dark"), min_area);
        add_boxes(objects, 1);
        add_boxes(others, boxes.size() + 1);
      }
    }
    if (boxes.size() < 2) {
      return Error(Errc::failed_precondition,
                   fmt::format("depth needs two regions{}; {} found {} large enough (min_area_px "
                               "{}, boxes >= 16x16 px)",
                               mode == "threshold" ? " (one on each side of the threshold)" : "",
                               mode, boxes.size(), min_area));
    }
    const cv::Rect full(0, 0, overview->header.width, overview->header.height);
    const double pixel_um = overview->header.pixel_size_nm * 1e-3;
    double aperture = p.number("aperture_um");
    if (std::isnan(aperture)) aperture = ctx.frames().get_param("aperture_um").value_or(50);

    for (int k = 0; k < 2; ++k)  // before any region is focused
      if ((boxes[k] & full) != boxes[k])
        return Error(
            Errc::invalid_argument,
            fmt::format("region {} ({},{},{},{}) lies outside the {}x{} frame", k + 1, boxes[k].x,
                        boxes[k].y, boxes[k].width, boxes[k].height, full.width, full.height));
    double wd[2], dof[2];
    int total_frames = 0;
    double sim_s = 0;
    for (int k = 0; k < 2; ++k) {
      FocusRunOptions ok = *o;
      ok.roi = boxes[k];
      ok.label = fmt::format("region{}_", k + 1);
      auto out = run_focus(ctx, ok, it);
      if (!out) return out.error();
      if (auto st = focus_failure(*out))
        return Error(Errc::failed_precondition, fmt::format("region {}: {}", k + 1, st.message()));
      total_frames += out->frames;
      sim_s += out->sim_span_s;
      const double step = out->result.focus_step;
      wd[k] = curve.wd_mm(step);
      dof[k] = vision::depth_of_focus_um(pixel_um, aperture, wd[k]);
      const std::string pre = ok.label;
      ctx.result_metric(pre + "focus_step", step);
      ctx.result_metric(pre + "wd_mm", wd[k]);
      ctx.result_metric(pre + "dof_um", dof[k]);
      ctx.result_metric(pre + "confidence", out->result.confidence);
      ctx.result_metric(pre + "x", boxes[k].x);
      ctx.result_metric(pre + "y", boxes[k].y);
      ctx.result_metric(pre + "w", boxes[k].width);
      ctx.result_metric(pre + "h", boxes[k].height);
    }
    const vision::InterObjectDepth d = vision::inter_object_depth(wd[0], wd[1], dof[0], dof[1]);
    ctx.result_metric("z_io_um", d.z_io_um);
    ctx.result_metric("z_io_uncertainty_um", d.uncertainty_um);
    ctx.result_metric("frames", total_frames);
    ctx.result_metric("sim_time_s", sim_s);
    ctx.result_metric("aperture_um", aperture);
    ctx.result_info("rois", mode);
    ctx.message(fmt::format("Z_io = {:.1f} +- {:.1f} um", d.z_io_um, d.uncertainty_um));
    return {};
  }
};

// ---------------------------------------------------------------------------------------------

/// Colour-mapped height with a colour bar labelled in um and a length scale bar.
cv::Mat render_height(const cv::Mat& height_um, double pixel_um) {
  double lo, hi;
  cv::minMaxLoc(height_um, &lo, &hi);
  if (hi - lo < 1e-9) hi = lo + 1e-9;
  cv::Mat norm;
  height_um.convertTo(norm, CV_8U, 255.0 / (hi - lo), -lo * 255.0 / (hi - lo));
  cv::Mat colour;
  cv::applyColorMap(norm, colour, cv::COLORMAP_VIRIDIS);
  const int bar_w = 90;
  cv::Mat out(colour.rows, colour.cols + bar_w, CV_8UC3, cv::Scalar(255, 255, 255));
  colour.copyTo(out(cv::Rect(0, 0, colour.cols, colour.rows)));
  for (int y = 10; y < colour.rows - 10; ++y) {
    const double v = 255.0 * (colour.rows - 10 - y) / std::max(1, colour.rows - 20);
    cv::Mat px(1, 1, CV_8U, cv::Scalar(v)), c;
    cv::applyColorMap(px, c, cv::COLORMAP_VIRIDIS);
    cv::line(out, {colour.cols + 8, y}, {colour.cols + 24, y}, cv::Scalar(c.at<cv::Vec3b>(0, 0)));
  }
  auto text = [&](const std::string& s, cv::Point at) {
    cv::putText(out, s, at, cv::FONT_HERSHEY_SIMPLEX, 0.35, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  };
  text(fmt::format("{:.1f} um", hi), {colour.cols + 27, 16});
  text(fmt::format("{:.1f} um", lo), {colour.cols + 27, colour.rows - 10});
  // Length scale bar: a round length near a quarter of the width.
  const double quarter_um = colour.cols * pixel_um / 4;
  const double mag = std::pow(10.0, std::floor(std::log10(quarter_um)));
  const double len_um = quarter_um >= 5 * mag ? 5 * mag : quarter_um >= 2 * mag ? 2 * mag : mag;
  const int len_px = static_cast<int>(std::round(len_um / pixel_um));
  cv::rectangle(out, {10, colour.rows - 14}, {10 + len_px, colour.rows - 10},
                cv::Scalar(255, 255, 255), cv::FILLED);
  cv::putText(out, fmt::format("{:g} um", len_um), {10, colour.rows - 18}, cv::FONT_HERSHEY_SIMPLEX,
              0.35, cv::Scalar(255, 255, 255), 1, cv::LINE_AA);
  return out;
}

class ShapeFromFocusTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    auto o = focus_options(p);
    if (!o) return o.error();
    std::uint32_t it = 0;
    FrameSource& src = ctx.frames();

    auto f0 = ctx.next_frame(o->timeout);
    if (!f0) return f0.error();
    const QualityVerdict qv = ctx.quality(**f0);
    if (!qv.passed)
      return Error(Errc::failed_precondition,
                   "shape-from-focus refused by the quality gate: " + qv.reason);
    const double pixel_um = (*f0)->header.pixel_size_nm * 1e-3;
    double aperture = p.number("aperture_um");
    if (std::isnan(aperture))
      aperture = src.get_param("aperture_um").value_or(50);
    else if (auto r = ctx.set_param("aperture_um", aperture); !r)
      return r.error();

    // The WD range: given, or centred on the best focus of the field with a step of one depth of
    // focus (eq. 4.2) so that every height is in focus in at least one image.
    double wd_lo = p.number("wd_min_mm"), wd_hi = p.number("wd_max_mm");
    double centre = src.get_param("wd_mm").value_or((*f0)->header.wd_mm);
    if (std::isnan(wd_lo) || std::isnan(wd_hi)) {
      if (p.flag("prefocus")) {
        auto pre = run_focus(ctx, *o, it);
        if (!pre) return pre.error();
        if (auto st = focus_failure(*pre)) return st;
        centre = src.get_param("wd_mm").value_or(centre);
      }
      const double half_mm = 0.5e-3 * p.number("range_um");
      wd_lo = centre - half_mm;
      wd_hi = centre + half_mm;
    }
    if (!(wd_hi > wd_lo))
      return Error(Errc::invalid_argument,
                   fmt::format("wd_max_mm {} must exceed wd_min_mm {}", wd_hi, wd_lo));
    const double dof_um = vision::depth_of_focus_um(pixel_um, aperture, 0.5 * (wd_lo + wd_hi));
    int n = static_cast<int>(p.integer("images"));
    if (n != 0 && n < 3)
      return Error(Errc::invalid_argument, fmt::format("images {}: shape from focus needs at least "
                                                       "3 images (0: one depth of focus per image)",
                                                       n));
    if (n == 0)
      n = std::clamp(static_cast<int>(std::ceil((wd_hi - wd_lo) * 1e3 / dof_um)) + 1, 5, 41);
    const double step_um = (wd_hi - wd_lo) * 1e3 / (n - 1);

    std::vector<cv::Mat> stack;
    std::vector<double> wd_um;
    for (int k = 0; k < n; ++k) {
      if (auto st = ctx.check()) return st;
      const double wd = wd_lo + (wd_hi - wd_lo) * k / (n - 1);
      auto ch = ctx.set_param("wd_mm", wd);
      if (!ch)
        return Error(ch.error().code, "cannot set the working distance: " + ch.error().message());
      auto f = ctx.next_frame(o->timeout);
      if (!f) return f.error();
      if ((*f)->header.sequence < ch->effective_from_sequence)
        return Error(Errc::internal, "stale frame in the stack");
      stack.push_back((*f)->image.clone());
      wd_um.push_back(ch->value * 1e3);
      if (p.flag("save_stack"))
        (void)ctx.save_frame(fmt::format("stack_{:02d}", k), **f, {{"wd_mm", ch->value}});
      Progress pr;
      pr.iteration = ++it;
      pr.frame_sequence = (*f)->header.sequence;
      pr.metrics = {{"stack_index", double(k)},
                    {"wd_mm", ch->value},
                    {"sharpness", vision::sharpness((*f)->image, o->function)}};
      pr.fraction = double(k + 1) / n;
      pr.message = fmt::format("stack image {}/{} at WD {:.4f} mm", k + 1, n, ch->value);
      ctx.progress(pr);
    }
    (void)ctx.set_param("wd_mm", centre);

    vision::ShapeFromFocusOptions so;
    so.window = static_cast<int>(p.integer("window"));
    so.smoothness = p.number("smoothness");
    vision::ShapeFromFocusResult sff;
    try {
      sff = vision::shape_from_focus(stack, wd_um, so);
    } catch (const std::exception& e) {
      return Error(Errc::invalid_argument, std::string("shape from focus: ") + e.what());
    }
    if (sff.valid_fraction <= 0)
      return Error(
          Errc::failed_precondition,
          fmt::format(
              "shape-from-focus refused: no pixel of the {} images has a focus peak (a textureless "
              "field, or a WD range {:.4f}..{:.4f} mm that holds no surface)",
              n, wd_lo, wd_hi));
    const auto dir = ctx.run_dir().path();
    if (auto st = io::write_float_tiff(
            (dir / "height_um.tiff").string(), sff.height_um, pixel_um * 1e3,
            {{"unit", "um"}, {"wd_min_mm", wd_lo}, {"wd_max_mm", wd_hi}, {"images", n}}))
      return st;
    if (auto st = io::write_height_ply((dir / "height.ply").string(), sff.height_um,
                                       sff.all_in_focus, {pixel_um, true, true}))
      return st;
    if (auto st = write_png((dir / "height.png").string(), render_height(sff.height_um, pixel_um)))
      return st;
    if (auto st = write_png((dir / "all_in_focus.png").string(), sff.all_in_focus)) return st;

    double lo, hi;
    cv::minMaxLoc(sff.height_um, &lo, &hi);
    ctx.result_metric("images", n);
    ctx.result_metric("wd_min_mm", wd_lo);
    ctx.result_metric("wd_max_mm", wd_hi);
    ctx.result_metric("wd_step_um", step_um);
    ctx.result_metric("dof_um", dof_um);
    ctx.result_metric("aperture_um", aperture);
    ctx.result_metric("valid_fraction", sff.valid_fraction);
    ctx.result_metric("height_min_um", lo);
    ctx.result_metric("height_max_um", hi);
    ctx.result_metric("frames", ctx.frames_used());
    ctx.result_info("height_map", "height_um.tiff");
    ctx.result_info("point_cloud", "height.ply");
    ctx.result_info("rendering", "height.png");
    return {};
  }
};

}  // namespace

core::Status register_focus_tasks(TaskRegistry& reg) {
  {
    TaskInfo t;
    t.name = "autofocus";
    t.description =
        "drive the focus step to the sharpest image (thesis 4.1; bracket, visual-servo or search)";
    t.moves_hardware = true;
    t.holds_imaging = true;  // a foreign brightness or focus change bends the focus curve
    t.params = focus_param_specs();
    t.params.push_back(text_param("roi", "", {}, "region x,y,w,h in pixels (empty: whole image)"));
    t.make = [] { return std::make_unique<AutofocusTask>(); };
    if (auto st = reg.add(std::move(t))) return st;
  }
  {
    TaskInfo t;
    t.name = "depth";
    t.description = "inter-object depth from per-region autofocus (thesis 4.2, eq. 4.24)";
    t.moves_hardware = true;
    t.holds_imaging = true;  // a foreign brightness or focus change bends the focus curve
    t.params = focus_param_specs();
    t.params.push_back(text_param("rois", "threshold", {"threshold", "watershed", "user"},
                                  "how the two regions are found"));
    t.params.push_back(text_param("user_rois", "", {}, "with rois=user: x,y,w,h;x,y,w,h"));
    t.params.push_back(number_param("threshold", -1, -1, 65535, "grey", "threshold (-1: Otsu)"));
    t.params.push_back(flag_param("dark", false, "objects darker than the background"));
    t.params.push_back(integer_param("min_area_px", 200, 1, 100000000, "px", "smallest region"));
    t.params.push_back(number_param("aperture_um", kNaN, 30, 100, "um",
                                    "aperture for the depth of focus (default: the SEM's)"));
    t.params.push_back(flag_param("prefocus", true, "autofocus the whole field before segmenting"));
    t.make = [] { return std::make_unique<DepthTask>(); };
    if (auto st = reg.add(std::move(t))) return st;
  }
  TaskInfo t;
  t.name = "shape-from-focus";
  t.description = "height map from a focus stack (thesis 4.3, algorithm 2): TIFF (um), PLY and PNG";
  t.moves_hardware = true;
  t.holds_imaging = true;
  t.params = focus_param_specs();
  t.params.push_back(number_param("wd_min_mm", kNaN, 1, 50, "mm",
                                  "stack range start (default: best focus - range/2)"));
  t.params.push_back(number_param("wd_max_mm", kNaN, 1, 50, "mm", "stack range end"));
  t.params.push_back(
      number_param("range_um", 60, 1, 10000, "um", "height range when wd_min/max are not given"));
  t.params.push_back(integer_param("images", 0, 0, 200, "",
                                   "stack size (0: one depth of focus per image, 5..41)"));
  t.params.push_back(
      number_param("aperture_um", kNaN, 30, 100, "um", "objective aperture (default: the SEM's)"));
  t.params.push_back(integer_param("window", vision::ShapeFromFocusOptions{}.window, 3, 31, "px",
                                   "n of the local normalised variance (eq. 4.25)"));
  t.params.push_back(number_param("smoothness", vision::ShapeFromFocusOptions{}.smoothness, 0, 1000,
                                  "", "surface fit regularisation"));
  t.params.push_back(flag_param("prefocus", true, "autofocus first to centre the range"));
  t.params.push_back(flag_param("save_stack", false, "save every stack image as TIFF"));
  t.make = [] { return std::make_unique<ShapeFromFocusTask>(); };
  return reg.add(std::move(t));
}

}  // namespace semservo::tasks
