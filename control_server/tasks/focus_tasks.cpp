// autofocus, depth and shape-from-focus (thesis chapter 4): the autofocus laws of
// semservo::control driven frame by frame through the image server, per-region depth from
// focus (section 4.2) and shape from focus (section 4.3, algorithm 2).
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <initializer_list>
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
  int max_frames = 0;   ///< 0: the law's own budget
  double alpha = kNaN;  ///< the servo laws' gain (NaN: the law's default)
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
  /// The quality gate's reason on the last rejected frame, after its focus step (a refusal far
  /// from focus, where no structure is expected, is then read as such).
  std::string gate_reason;
  int gate_passed = 0;  ///< frames the quality gate passed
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

/// The sharpness of a frame in `roi`; of the whole frame where the ROI does not fit it.
double sharpness_in(const core::Frame& fr, vision::SharpnessFunction function, cv::Rect roi) {
  if (!roi.empty() && (roi & cv::Rect(0, 0, fr.image.cols, fr.image.rows)) != roi) roi = {};
  return vision::sharpness(fr.image, function, roi);
}

/// The law of `o.method`, with the gain `o.alpha` for the servo laws when it is given.
std::unique_ptr<control::AutofocusLaw> make_law(const FocusRunOptions& o,
                                                control::AutofocusCommonOptions common) {
  if (std::isfinite(o.alpha) && o.method == control::AutofocusMethod::visual_servo) {
    control::VisualServoOptions v;
    v.alpha = o.alpha;
    return std::make_unique<control::VisualServoAutofocus>(std::move(common), v);
  }
  if (std::isfinite(o.alpha) && o.method == control::AutofocusMethod::thesis_servo) {
    control::ThesisServoOptions t;
    t.alpha = o.alpha;
    return std::make_unique<control::ThesisServoAutofocus>(std::move(common), t);
  }
  return control::make_autofocus_law(o.method, std::move(common));
}

/// One autofocus law driven against the image server: the law's search, then the verification
/// of a converged result. The ROI is applied in normal frames; a search frame with a reduced
/// area scans exactly the searched region. Restores the scan settings when the search ends, the
/// lens unless the result verified.
class FocusRun {
 public:
  /// `first`: a frame of the field (its size sets the search area); `o.roi` lies inside it.
  FocusRun(TaskContext& ctx, const FocusRunOptions& o, std::uint32_t& iteration,
           const core::Frame& first, double snr_floor_db)
      : ctx_(ctx),
        src_(ctx.frames()),
        o_(o),
        iteration_(iteration),
        curve_(o.curve_z0_mm),
        search_area_(!o.roi.empty() ? o.roi
                                    : cv::Rect(first.header.width / 4, first.header.height / 4,
                                               std::max(8, first.header.width / 2),
                                               std::max(8, first.header.height / 2))),
        law_(make_law(o, law_options(snr_floor_db))),
        out_(starting_at(src_.get_param("wd_mm").value_or(kNaN))),
        focus_restorer_(ctx, out_.start_wd_mm),
        detector0_(detector_settings(src_)),
        scan_restorer_(ctx, ScanSettings::read(src_)),
        user_dwell_(src_.get_param("dwell_ns").value_or(first.header.dwell_ns)),
        search_dwell_(std::isnan(o.search_dwell_ns) ? std::max(50.0, std::round(user_dwell_ / 2))
                                                    : o.search_dwell_ns) {}

  core::Result<FocusRunOutcome> run();

 private:
  control::AutofocusCommonOptions law_options(double snr_floor_db) const;
  static FocusRunOutcome starting_at(double wd_mm) {
    FocusRunOutcome out;
    out.start_wd_mm = wd_mm;
    return out;
  }
  /// Drives the law until it stops proposing focus steps.
  core::Status search();
  /// Scan area and dwell for the law's scan mode.
  core::Status set_scan_mode(control::ScanMode mode);
  /// Sets the focus step and waits for a frame scanned at it.
  core::Result<core::FramePtr> frame_at_step(int step);
  /// A verification frame: normal mode (the scan restorer put back the user's area and dwell),
  /// scored like the law's normal frames.
  core::Result<ScoredFrame> scan_at(int step);
  /// Checks a converged result (verify_focus) and that brightness and contrast stayed put.
  core::Status verify();
  void count(const core::Frame& fr);
  void report(const core::Frame& fr, int step, double sharpness, double snr_db, bool search,
              std::string message);
  /// Times, and a hint when a failed run's last frame is clipped.
  void finish();

  TaskContext& ctx_;
  FrameSource& src_;
  const FocusRunOptions& o_;
  std::uint32_t& iteration_;
  const core::FocusCurve curve_;
  const cv::Rect search_area_;
  std::unique_ptr<control::AutofocusLaw> law_;
  FocusRunOutcome out_;
  FocusRestorer focus_restorer_;  // declared first: runs after the scan restorer
  const std::pair<double, double> detector0_;
  ScanRestorer scan_restorer_;
  const double user_dwell_, search_dwell_;
  std::vector<ScoredFrame> normal_frames_;  // every frame scored in normal mode
  const std::chrono::steady_clock::time_point t0_ = std::chrono::steady_clock::now();
  std::optional<control::ScanMode> mode_;
  std::int64_t sim_t0_ = -1, sim_t1_ = 0;
};

control::AutofocusCommonOptions FocusRun::law_options(double snr_floor_db) const {
  control::AutofocusCommonOptions common;
  common.min_step = o_.min_step;
  common.max_step = o_.max_step;
  common.wd_mm_of_step = [curve = curve_](double f) { return curve.wd_mm(f); };
  if (o_.max_frames > 0) common.max_frames = o_.max_frames;
  common.snr_floor_db = snr_floor_db;
  return common;
}

core::Result<FocusRunOutcome> FocusRun::run() {
  if (auto st = search()) return st;
  scan_restorer_.restore();
  out_.result = law_->result();
  if (out_.gate_passed == 0 && out_.frames > 0) {
    out_.result.status = control::AutofocusStatus::failed;
    out_.result.focus_step = -1;
    out_.result.reason = fmt::format("none of the {} frames passed the quality gate", out_.frames);
  }
  if (out_.result.status == control::AutofocusStatus::converged) {
    if (auto st = verify()) return st;
  }
  finish();
  return std::move(out_);
}

core::Status FocusRun::search() {
  while (true) {
    if (auto st = ctx_.check()) return st;
    control::FocusProposal prop = law_->next();
    if (prop.status != control::AutofocusStatus::running) return {};
    if (!mode_ || *mode_ != prop.scan_mode) {
      if (auto st = set_scan_mode(prop.scan_mode)) return st;
    }
    auto frame = frame_at_step(prop.focus_step);
    if (!frame) return frame.error();
    const core::Frame& fr = **frame;
    const bool search = prop.scan_mode == control::ScanMode::search;
    cv::Rect score_roi;
    if (!search || !o_.reduced_area) {
      score_roi = (search && !o_.reduced_area) ? search_area_ : o_.roi;
    }
    const double s = sharpness_in(fr, o_.function, score_roi);
    const QualityVerdict qv = ctx_.quality(fr);
    if (!qv.passed)
      out_.gate_reason = fmt::format("step {}, {}", prop.focus_step, qv.reason);
    else
      ++out_.gate_passed;
    out_.best_snr_db = std::max(out_.best_snr_db, qv.snr_db);
    law_->observe(prop.focus_step, s, qv.snr_db);
    if (sim_t0_ < 0) sim_t0_ = fr.header.scan_start_ns;
    count(fr);
    out_.last_frame = *frame;
    if (!search) normal_frames_.push_back({prop.focus_step, s, mean_grey(fr.image), qv, *frame});
    report(fr, prop.focus_step, s, qv.snr_db, search,
           fmt::format("{}focus step {}: {} {:.5g}{}", o_.label, prop.focus_step,
                       to_string(o_.function), s, qv.passed ? "" : " (below the quality gate)"));
  }
}

core::Status FocusRun::set_scan_mode(control::ScanMode mode) {
  const bool search = mode == control::ScanMode::search;
  if (search && o_.reduced_area) {
    for (auto [n, val] : {std::pair{"scan_w", 0.0},
                          {"scan_h", 0.0},
                          {"scan_x", double(search_area_.x)},
                          {"scan_y", double(search_area_.y)},
                          {"scan_w", double(search_area_.width)},
                          {"scan_h", double(search_area_.height)}}) {
      auto r = ctx_.set_param(n, val);
      if (!r)
        return Error(r.error().code, "cannot set the search scan area: " + r.error().message());
    }
  } else if (!search && o_.reduced_area && mode_) {
    for (auto [n, val] :
         {std::pair{"scan_w", 0.0}, {"scan_h", 0.0}, {"scan_x", 0.0}, {"scan_y", 0.0}}) {
      auto r = ctx_.set_param(n, val);
      if (!r) return Error(r.error().code, "cannot restore the scan area: " + r.error().message());
    }
  }
  auto r = ctx_.set_param("dwell_ns", search ? search_dwell_ : user_dwell_);
  if (!r) return Error(r.error().code, "cannot set the dwell time: " + r.error().message());
  mode_ = mode;
  return {};
}

core::Result<core::FramePtr> FocusRun::frame_at_step(int step) {
  auto change = ctx_.set_param("focus_step", step);
  if (!change)
    return Error(change.error().code, "cannot set the focus step: " + change.error().message());
  // next_frame() only returns frames scanned after the change took effect; check it anyway.
  while (true) {
    auto f = ctx_.next_frame(o_.timeout);
    if (!f) return f.error();
    if ((*f)->header.sequence >= change->effective_from_sequence && (*f)->header.focus_step == step)
      return *f;
  }
}

core::Result<ScoredFrame> FocusRun::scan_at(int step) {
  if (auto st = ctx_.check()) return st;
  auto f = frame_at_step(step);
  if (!f) return f.error();
  const core::Frame& fr = **f;
  ScoredFrame sf{step, sharpness_in(fr, o_.function, o_.roi), mean_grey(fr.image), ctx_.quality(fr),
                 *f};
  count(fr);
  report(fr, step, sf.sharpness, sf.verdict.snr_db, false,
         fmt::format("{}verify focus step {}: {} {:.5g}", o_.label, step, to_string(o_.function),
                     sf.sharpness));
  return sf;
}

core::Status FocusRun::verify() {
  std::string error;
  const int law_step = out_.result.focus_step;
  int step = law_step;
  const std::string why =
      verify_focus([this](int s) { return scan_at(s); }, o_, step, normal_frames_, out_, error);
  if (!error.empty()) {
    if (auto st = ctx_.check()) return st;
    return Error(Errc::unavailable, "autofocus verification: " + error);
  }
  const auto detector1 = detector_settings(src_);
  std::string changed;
  if (detector1 != detector0_ && !(std::isnan(detector0_.first) && std::isnan(detector1.first))) {
    changed = fmt::format("brightness/contrast changed from {}/{} % to {}/{} % during the run",
                          detector0_.first, detector0_.second, detector1.first, detector1.second);
  }
  const std::string fail = !why.empty() ? why : changed;
  if (!fail.empty()) {
    out_.result.status = control::AutofocusStatus::failed;
    out_.result.reason = fmt::format("the result, step {}, did not verify: {}", law_step, fail);
    out_.result.focus_step = -1;
  } else {
    if (step != law_step) {
      out_.verification += fmt::format(" (the law stopped at {})", law_step);
      out_.result.focus_step = step;
      out_.result.wd_mm = curve_.wd_mm(step);
    }
    focus_restorer_.keep();
  }
  return {};
}

void FocusRun::count(const core::Frame& fr) {
  ++out_.frames;
  out_.scan_time_s += 1e-9 * static_cast<double>(fr.header.scan_end_ns - fr.header.scan_start_ns);
  sim_t1_ = fr.header.scan_end_ns;
}

void FocusRun::report(const core::Frame& fr, int step, double sharpness, double snr_db, bool search,
                      std::string message) {
  Progress p;
  p.iteration = ++iteration_;
  p.frame_sequence = fr.header.sequence;
  p.metrics = {{o_.label + "focus_step", double(step)},
               {o_.label + "sharpness", sharpness},
               {o_.label + "snr_db", snr_db},
               {"search_frame", search ? 1.0 : 0.0}};
  p.message = std::move(message);
  ctx_.progress(p);
}

void FocusRun::finish() {
  out_.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  out_.sim_span_s = sim_t0_ >= 0 ? 1e-9 * static_cast<double>(sim_t1_ - sim_t0_) : 0;
  if (out_.result.status != control::AutofocusStatus::converged && out_.last_frame) {
    const auto clip = vision::clipped_fraction(out_.last_frame->image);
    if (clip.total() > 0.25) {
      out_.result.reason += fmt::format(
          "; {:.0f} % of the last frame's pixels are clipped (black {:.0f} %, white {:.0f} %) at "
          "brightness {} %, contrast {} %: bring the image inside the detector's range",
          100 * clip.total(), 100 * clip.black, 100 * clip.white, detector0_.first,
          detector0_.second);
    }
  }
}

/// Runs one autofocus law against the image server (FocusRun) once the ROI is known to fit the
/// field.
core::Result<FocusRunOutcome> run_focus(TaskContext& ctx, const FocusRunOptions& o,
                                        std::uint32_t& iteration) {
  // A gate's SNR floor, where it has one, is the law's: a run whose every frame is below it
  // refuses. A run in which no frame passes the gate (no structure) refuses as well (FocusRun).
  auto first = ctx.next_frame(o.timeout);
  if (!first) return first.error();
  const QualityVerdict v0 = ctx.quality(**first);
  const double snr_floor_db =
      std::isfinite(v0.threshold_db) ? v0.threshold_db : vision::kSnrFloorDb;
  const int full_w = (*first)->header.width, full_h = (*first)->header.height;
  const cv::Rect& roi = o.roi;
  if (!roi.empty() && (roi & cv::Rect(0, 0, full_w, full_h)) != roi) {
    return Error(Errc::invalid_argument,
                 fmt::format("roi {},{},{},{} lies outside the {}x{} frame", roi.x, roi.y,
                             roi.width, roi.height, full_w, full_h));
  }
  FocusRun run(ctx, o, iteration, **first, snr_floor_db);
  return run.run();
}

core::Result<FocusRunOptions> focus_options(const Params& p) {
  FocusRunOptions o;
  const std::string& m = p.text("method");
  o.method = m == "vs"       ? control::AutofocusMethod::visual_servo
             : m == "thesis" ? control::AutofocusMethod::thesis_servo
             : m == "search" ? control::AutofocusMethod::search
                             : control::AutofocusMethod::bracket_fit;
  o.alpha = p.number("alpha");
  if (std::isfinite(o.alpha) && o.method != control::AutofocusMethod::visual_servo &&
      o.method != control::AutofocusMethod::thesis_servo) {
    return Error(
        Errc::invalid_argument,
        fmt::format("alpha is the gain of the vs and thesis laws; method '{}' has none", m));
  }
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

/// The autofocus parameters, then a task's own.
std::vector<ParamSpec> focus_param_specs(std::initializer_list<ParamSpec> own) {
  std::vector<ParamSpec> specs = {
      text_param("method", "bracket", {"bracket", "vs", "thesis", "search"},
                 "bracket: coarse bracket + peak fit (<= 15 frames); vs: thesis visual-servo law "
                 "with safeguards; thesis: algorithm 1 exactly as written; search: thesis "
                 "baseline"),
      number_param("alpha", kNaN, 1, 10000, "",
                   "gain alpha of the vs and thesis laws, eq. 4.19 (default 300)"),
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
  specs.insert(specs.end(), own.begin(), own.end());
  return specs;
}

core::Status focus_failure(const FocusRunOutcome& out) {
  const auto& r = out.result;
  if (r.status == control::AutofocusStatus::converged) return {};
  std::string reason = r.reason.empty() ? "autofocus did not converge" : r.reason;
  if (!out.gate_reason.empty()) reason += "; quality gate: " + out.gate_reason;
  return Error(Errc::failed_precondition, "autofocus refused: " + reason);
}

/// A task on the autofocus parameters: run_with gets them parsed, and the progress iteration
/// its autofocus runs count on.
class FocusTask : public Task {
 public:
  core::Status run(TaskContext& ctx) final {
    auto o = focus_options(ctx.params());
    if (!o) return o.error();
    std::uint32_t it = 0;
    return run_with(ctx, *o, it);
  }

 protected:
  virtual core::Status run_with(TaskContext& ctx, FocusRunOptions& o, std::uint32_t& it) = 0;
};

class AutofocusTask final : public FocusTask {
  core::Status run_with(TaskContext& ctx, FocusRunOptions& o, std::uint32_t& it) override {
    auto roi = io::parse_rect(ctx.params().text("roi"), "roi");
    if (!roi) return roi.error();
    o.roi = *roi;
    ctx.plot({"sharpness",
              "Sharpness vs focus step",
              "focus_step",
              {"sharpness"},
              "focus step",
              "sharpness",
              {}});
    auto out = run_focus(ctx, o, it);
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
    ctx.result_info("function", std::string(vision::to_string(o.function)));
    ctx.result_info("reason", r.reason);
    const bool ok = r.status == control::AutofocusStatus::converged;
    if (out->last_frame)
      (void)ctx.save_frame(ok ? "focused" : "last", *out->last_frame,
                           {{"focus_step", out->last_frame->header.focus_step}});
    return focus_failure(*out);
  }
};

// ---------------------------------------------------------------------------------------------

/// The depth task's two regions found in the overview: watershed, or one region of each
/// polarity of a threshold (thesis 4.2).
std::vector<cv::Rect> segmented_boxes(const Params& p, const cv::Mat& image,
                                      const std::string& mode, int min_area) {
  std::vector<cv::Rect> boxes;
  cv::Mat img8;
  if (image.depth() == CV_16U)
    image.convertTo(img8, CV_8U, 1.0 / 257);
  else
    img8 = image;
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
    // The object's box reaches over its outline (vision::outline_box): its face is plain
    // and its focus curve mostly noise; the plane's box does not (it would take the object's
    // outline).
    const int margin = static_cast<int>(p.integer("edge_margin_px"));
    for (const auto& r : objects) {
      const cv::Rect b = vision::inscribed_box(r.mask);
      if (b.width < 16 || b.height < 16) continue;
      boxes.push_back(vision::outline_box(r.mask, margin));
      break;
    }
    add_boxes(others, boxes.size() + 1);
  }
  return boxes;
}

class DepthTask final : public FocusTask {
  core::Status run_with(TaskContext& ctx, FocusRunOptions& o, std::uint32_t& it) override {
    const auto& p = ctx.params();
    const core::FocusCurve curve(o.curve_z0_mm);

    // A sharp overview for the segmentation: autofocus on the whole field first.
    core::FramePtr overview;
    if (p.flag("prefocus")) {
      auto pre = run_focus(ctx, o, it);
      if (!pre) return pre.error();
      if (auto st = focus_failure(*pre)) return st;
      overview = pre->last_frame;
    } else {
      auto f = ctx.next_frame(o.timeout);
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
      boxes = segmented_boxes(p, overview->image, mode, min_area);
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
      FocusRunOptions ok = o;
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

/// A focus stack's working-distance range and the focus the lens returns to after it.
struct StackRange {
  double wd_lo_mm, wd_hi_mm, centre_mm;
};

/// The WD range: given, or centred on the best focus of the field with a step of one depth of
/// focus (eq. 4.2) so that every height is in focus in at least one image.
core::Result<StackRange> stack_range(TaskContext& ctx, const FocusRunOptions& o,
                                     const core::Frame& f0, std::uint32_t& it) {
  const auto& p = ctx.params();
  FrameSource& src = ctx.frames();
  StackRange r{p.number("wd_min_mm"), p.number("wd_max_mm"),
               src.get_param("wd_mm").value_or(f0.header.wd_mm)};
  if (std::isnan(r.wd_lo_mm) || std::isnan(r.wd_hi_mm)) {
    if (p.flag("prefocus")) {
      auto pre = run_focus(ctx, o, it);
      if (!pre) return pre.error();
      if (auto st = focus_failure(*pre)) return st;
      r.centre_mm = src.get_param("wd_mm").value_or(r.centre_mm);
    }
    const double half_mm = 0.5e-3 * p.number("range_um");
    r.wd_lo_mm = r.centre_mm - half_mm;
    r.wd_hi_mm = r.centre_mm + half_mm;
  }
  if (!(r.wd_hi_mm > r.wd_lo_mm))
    return Error(Errc::invalid_argument,
                 fmt::format("wd_max_mm {} must exceed wd_min_mm {}", r.wd_hi_mm, r.wd_lo_mm));
  return r;
}

/// The focus stack: one fresh frame at each of `n` working distances across the range.
struct FocusStack {
  std::vector<cv::Mat> images;
  std::vector<double> wd_um;
};

core::Result<FocusStack> acquire_stack(TaskContext& ctx, const FocusRunOptions& o,
                                       const StackRange& range, int n, std::uint32_t& it) {
  FocusStack stack;
  for (int k = 0; k < n; ++k) {
    if (auto st = ctx.check()) return st;
    const double wd = range.wd_lo_mm + (range.wd_hi_mm - range.wd_lo_mm) * k / (n - 1);
    auto ch = ctx.set_param("wd_mm", wd);
    if (!ch)
      return Error(ch.error().code, "cannot set the working distance: " + ch.error().message());
    auto f = ctx.next_frame(o.timeout);
    if (!f) return f.error();
    if ((*f)->header.sequence < ch->effective_from_sequence)
      return Error(Errc::internal, "stale frame in the stack");
    stack.images.push_back((*f)->image.clone());
    stack.wd_um.push_back(ch->value * 1e3);
    if (ctx.params().flag("save_stack"))
      (void)ctx.save_frame(fmt::format("stack_{:02d}", k), **f, {{"wd_mm", ch->value}});
    Progress pr;
    pr.iteration = ++it;
    pr.frame_sequence = (*f)->header.sequence;
    pr.metrics = {{"stack_index", double(k)},
                  {"wd_mm", ch->value},
                  {"sharpness", vision::sharpness((*f)->image, o.function)}};
    pr.fraction = double(k + 1) / n;
    pr.message = fmt::format("stack image {}/{} at WD {:.4f} mm", k + 1, n, ch->value);
    ctx.progress(pr);
  }
  return stack;
}

/// The height map as float TIFF (um), PLY point cloud and rendering, and the all-in-focus image.
core::Status write_shape(const std::filesystem::path& dir, const vision::ShapeFromFocusResult& sff,
                         double pixel_um, const StackRange& range, int n) {
  if (auto st =
          io::write_float_tiff((dir / "height_um.tiff").string(), sff.height_um, pixel_um * 1e3,
                               {{"unit", "um"},
                                {"wd_min_mm", range.wd_lo_mm},
                                {"wd_max_mm", range.wd_hi_mm},
                                {"images", n}}))
    return st;
  if (auto st = io::write_height_ply((dir / "height.ply").string(), sff.height_um, sff.all_in_focus,
                                     {pixel_um, true, true}))
    return st;
  if (auto st = write_png((dir / "height.png").string(), render_height(sff.height_um, pixel_um)))
    return st;
  return write_png((dir / "all_in_focus.png").string(), sff.all_in_focus);
}

class ShapeFromFocusTask final : public FocusTask {
  core::Status run_with(TaskContext& ctx, FocusRunOptions& o, std::uint32_t& it) override {
    const auto& p = ctx.params();
    auto f0 = ctx.next_frame(o.timeout);
    if (!f0) return f0.error();
    const QualityVerdict qv = ctx.quality(**f0);
    if (!qv.passed)
      return Error(Errc::failed_precondition,
                   "shape-from-focus refused by the quality gate: " + qv.reason);
    const double pixel_um = (*f0)->header.pixel_size_nm * 1e-3;
    double aperture = p.number("aperture_um");
    int n = static_cast<int>(p.integer("images"));
    if (n != 0 && n < 3)
      return Error(Errc::invalid_argument, fmt::format("images {}: shape from focus needs at least "
                                                       "3 images (0: one depth of focus per image)",
                                                       n));
    // With a stack size and no aperture, the aperture follows from eq. 4.2 for the step.
    const bool aperture_for_step = std::isnan(aperture) && n > 0;
    if (std::isnan(aperture))
      aperture = ctx.frames().get_param("aperture_um").value_or(50);
    else if (auto r = ctx.set_param("aperture_um", aperture); !r)
      return r.error();
    auto range = stack_range(ctx, o, **f0, it);
    if (!range) return range.error();
    const double wd_lo = range->wd_lo_mm, wd_hi = range->wd_hi_mm;
    if (aperture_for_step) {
      aperture = vision::aperture_for_depth_step_um(
          pixel_um, 0.5 * (wd_lo + wd_hi), (wd_hi - wd_lo) * 1e3 / (n - 1), {30, 50, 70, 100});
      if (auto r = ctx.set_param("aperture_um", aperture); !r) return r.error();
    }
    const double dof_um = vision::depth_of_focus_um(pixel_um, aperture, 0.5 * (wd_lo + wd_hi));
    if (n == 0)
      n = std::clamp(static_cast<int>(std::ceil((wd_hi - wd_lo) * 1e3 / dof_um)) + 1, 5, 41);
    const double step_um = (wd_hi - wd_lo) * 1e3 / (n - 1);
    auto stack = acquire_stack(ctx, o, *range, n, it);
    if (!stack) return stack.error();
    (void)ctx.set_param("wd_mm", range->centre_mm);

    vision::ShapeFromFocusOptions so;
    so.window = static_cast<int>(p.integer("window"));
    so.smoothness = p.number("smoothness");
    so.mode_tolerance_steps = p.number("mode_tolerance_steps");
    vision::ShapeFromFocusResult sff;
    try {
      sff = vision::shape_from_focus(stack->images, stack->wd_um, so);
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
    if (auto st = write_shape(ctx.run_dir().path(), sff, pixel_um, *range, n)) return st;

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
  // They hold the imaging: a foreign brightness or focus change bends the focus curve.
  return add_tasks(
      reg, {task_info<AutofocusTask>(
                "autofocus",
                "drive the focus step to the sharpest image (thesis 4.1; bracket, visual-servo or "
                "search)",
                TaskAccess::holds_imaging,
                focus_param_specs(
                    {text_param("roi", "", {}, "region x,y,w,h in pixels (empty: whole image)")})),
            task_info<DepthTask>(
                "depth", "inter-object depth from per-region autofocus (thesis 4.2, eq. 4.24)",
                TaskAccess::holds_imaging,
                focus_param_specs(
                    {text_param("rois", "threshold", {"threshold", "watershed", "user"},
                                "how the two regions are found"),
                     text_param("user_rois", "", {}, "with rois=user: x,y,w,h;x,y,w,h"),
                     number_param("threshold", -1, -1, 65535, "grey", "threshold (-1: Otsu)"),
                     flag_param("dark", false, "objects darker than the background"),
                     integer_param("edge_margin_px", -1, -1, 64, "px",
                                   "with rois=threshold: the object's box reaches this far over "
                                   "its outline (-1: width / 128, at least 2)"),
                     integer_param("min_area_px", 200, 1, 100000000, "px", "smallest region"),
                     number_param("aperture_um", kNaN, 30, 100, "um",
                                  "aperture for the depth of focus (default: the SEM's)"),
                     flag_param("prefocus", true, "autofocus the whole field before segmenting")})),
            task_info<ShapeFromFocusTask>(
                "shape-from-focus",
                "height map from a focus stack (thesis 4.3, algorithm 2): TIFF (um), PLY and PNG",
                TaskAccess::holds_imaging,
                focus_param_specs(
                    {number_param("wd_min_mm", kNaN, 1, 50, "mm",
                                  "stack range start (default: best focus - range/2)"),
                     number_param("wd_max_mm", kNaN, 1, 50, "mm", "stack range end"),
                     number_param("range_um", 60, 1, 10000, "um",
                                  "height range when wd_min/max are not given"),
                     integer_param("images", 0, 0, 200, "",
                                   "stack size (0: one depth of focus per image, 5..41)"),
                     number_param("aperture_um", kNaN, 30, 100, "um",
                                  "objective aperture (default: with images > 0, the smallest of "
                                  "30/50/70/100 whose depth of focus, eq. 4.2, is at most 0.4 of "
                                  "the step, else 100; with images 0, the SEM's)"),
                     integer_param("window", vision::ShapeFromFocusOptions{}.window, 3, 31, "px",
                                   "n of the local normalised variance (eq. 4.25)"),
                     number_param("smoothness", vision::ShapeFromFocusOptions{}.smoothness, 0, 1000,
                                  "", "surface fit regularisation"),
                     number_param("mode_tolerance_steps", 1.5, -1, 100, "steps",
                                  "per region (Otsu on the all-in-focus image), drop pixels this "
                                  "far from the region's most frequent index (thesis 4.3.2; -1: "
                                  "off)"),
                     flag_param("prefocus", true, "autofocus first to centre the range"),
                     flag_param("save_stack", false, "save every stack image as TIFF")}))});
}

}  // namespace semservo::tasks
