// autostigmate and autofocus-stigmate: the stigmators (and the focus) set by line searches of
// the sharpness (semservo::control::StigmationSearch) driven frame by frame through the image
// server; the focus brought near first by the bracket autofocus law (docs/tasks.md).
#include <cmath>
#include <limits>
#include <optional>

#include <fmt/format.h>

#include "semservo/control/autofocus.hpp"
#include "semservo/control/stigmation.hpp"
#include "semservo/core/focus_curve.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/directional_sharpness.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
/// The final frame must beat the start by this fraction, unless the start was already within one
/// fine spacing of the result (a field stigmated before), where it must not lose more than it.
constexpr double kImproveMargin = 0.02;

/// The stigmators and the lens as the run found them; put back unless the result verified.
class StartRestorer {
 public:
  StartRestorer(TaskContext& ctx, double x, double y, double wd_mm)
      : ctx_(ctx), x_(x), y_(y), wd_mm_(wd_mm) {}
  ~StartRestorer() {
    if (keep_) return;
    (void)ctx_.set_param("stigmator_x", x_);
    (void)ctx_.set_param("stigmator_y", y_);
    if (std::isfinite(wd_mm_)) (void)ctx_.set_param("wd_mm", wd_mm_);
  }
  void keep() { keep_ = true; }

 private:
  TaskContext& ctx_;
  double x_, y_, wd_mm_;
  bool keep_ = false;
};

constexpr const char* kLeastDirectional = "least_directional";
/// The final frame may fall this far below the sharpest line frame (noise, a slow drift), as in
/// the autofocus verification.
constexpr double kBeatenTolerance = 0.9;
/// How far below a lower focus target the lens goes first (steps): more than its play.
constexpr double kFocusBacklashSteps = 2;

struct StigRunOptions {
  /// The score: a sharpness function, or nothing for the least directional sharpness
  /// (vision::directional_sharpness), which peaks at zero residual astigmatism at any focus.
  std::optional<vision::SharpnessFunction> function;
  bool with_focus = false;
  double span_pct = 50, fine_fraction = 0.25, focus_span_steps = 1;
  int points = 5, fine_points = 5, focus_points = 4;
  int max_frames = 30;
  double min_contrast = 0.03;
  int min_step = 573, max_step = 1218;
  double curve_z0_mm = 10;
  std::chrono::milliseconds timeout{5000};
};

/// One run: the start frame (quality gate, start sharpness), the autofocus law when asked, the
/// line searches, the final frame at the result.
class StigRun {
 public:
  StigRun(TaskContext& ctx, const StigRunOptions& o)
      : ctx_(ctx),
        o_(o),
        curve_(o.curve_z0_mm),
        x0_(ctx.frames().get_param("stigmator_x").value_or(0)),
        y0_(ctx.frames().get_param("stigmator_y").value_or(0)),
        wd0_(ctx.frames().get_param("wd_mm").value_or(kNaN)),
        restorer_(ctx, x0_, y0_, wd0_) {}

  core::Status run();

 private:
  /// Scans a fresh frame after the last set and scores it (with `function`, else the run's
  /// score).
  core::Result<double> score_frame(const std::string& what,
                                   std::optional<vision::SharpnessFunction> function = {});
  core::Status autofocus(double& focus);
  control::StigmationOptions search_options(int frames_used) const;
  core::Status apply(const control::StigmationSearch::Proposal& p);
  core::Status verify(const control::StigmationResult& r, double s_best_seen);

  TaskContext& ctx_;
  const StigRunOptions& o_;
  const core::FocusCurve curve_;
  const double x0_, y0_, wd0_;
  StartRestorer restorer_;
  double s0_ = kNaN;
  std::uint32_t iteration_ = 0;
  core::FramePtr last_;
  std::optional<double> focus_set_;  ///< fractional focus step last set
  /// stigmator_x, stigmator_y, wd_mm as last set by the run (NaN: not yet)
  double in_force_[3] = {kNaN, kNaN, kNaN};
};

core::Result<double> StigRun::score_frame(const std::string& what,
                                          std::optional<vision::SharpnessFunction> function) {
  if (auto st = ctx_.check()) return st;
  auto f = ctx_.next_frame(o_.timeout);
  if (!f) return f.error();
  last_ = *f;
  if (!function) function = o_.function;
  const double s = function ? vision::sharpness((*f)->image, *function)
                            : vision::directional_sharpness((*f)->image).least;
  Progress p;
  p.iteration = ++iteration_;
  p.frame_sequence = (*f)->header.sequence;
  p.metrics = {{"stigmator_x", (*f)->header.stigmator_x},
               {"stigmator_y", (*f)->header.stigmator_y},
               {"focus_step", focus_set_.value_or((*f)->header.focus_step)},
               {"sharpness", s}};
  p.message = fmt::format(
      "{}: stigmators {:.2f} / {:.2f} %, focus {:.2f}: {} {:.5g}", what, (*f)->header.stigmator_x,
      (*f)->header.stigmator_y, focus_set_.value_or((*f)->header.focus_step),
      function ? std::string(vision::to_string(*function)) : kLeastDirectional, s);
  ctx_.progress(p);
  return s;
}

core::Status StigRun::autofocus(double& focus) {
  control::AutofocusCommonOptions common;
  common.min_step = o_.min_step;
  common.max_step = o_.max_step;
  common.wd_mm_of_step = [c = curve_](double f) { return c.wd_mm(f); };
  common.snr_floor_db = vision::kSnrFloorDb;
  control::BracketFitOptions bo;
  bo.search_scan = false;  // every frame full field, so all scores compare
  bo.extra_frames = 0;     // the joint budget keeps its frames for the stigmators
  control::BracketFitAutofocus law(common, bo);
  int passed = 0;  // a field far out of focus holds no structure: the gate judges the run
  std::string gate_reason;
  while (true) {
    const control::FocusProposal prop = law.next();
    if (prop.status != control::AutofocusStatus::running) break;
    auto ch = ctx_.set_param("focus_step", prop.focus_step);
    if (!ch) return Error(ch.error().code, "cannot set the focus step: " + ch.error().message());
    focus_set_ = prop.focus_step;
    in_force_[2] = kNaN;
    // The law's own score: the normalised variance it is tuned on sees a field far out of
    // focus, where the directional energy is all noise.
    auto s = score_frame(fmt::format("autofocus step {}", prop.focus_step),
                         vision::SharpnessFunction::normalized_variance);
    if (!s) return s.error();
    const QualityVerdict qv = ctx_.quality(*last_);
    if (qv.passed)
      ++passed;
    else
      gate_reason = qv.reason;
    law.observe(prop.focus_step, *s, qv.snr_db);
  }
  if (passed == 0)
    return Error(Errc::failed_precondition,
                 fmt::format("refused by the quality gate: none of the {} autofocus frames "
                             "passed it: {}",
                             law.history().size(), gate_reason));
  const auto& r = law.result();
  if (r.status != control::AutofocusStatus::converged)
    return Error(Errc::failed_precondition,
                 "autofocus-stigmate refused: the autofocus did not converge: " + r.reason);
  focus = r.focus_step;
  return {};
}

control::StigmationOptions StigRun::search_options(int frames_used) const {
  using control::StigAxis;
  control::StigmationOptions so;
  const double fine = o_.span_pct * o_.fine_fraction;
  so.schedule = {{StigAxis::stigmator_x, o_.span_pct, o_.points},
                 {StigAxis::stigmator_y, o_.span_pct, o_.points}};
  // The fine focus between the passes: after the first, the probe is near round and the focus
  // peak sharp (while the astigmatism is large the directional score is flat through focus).
  if (o_.with_focus) so.schedule.push_back({StigAxis::focus, o_.focus_span_steps, o_.focus_points});
  so.schedule.push_back({StigAxis::stigmator_x, fine, o_.fine_points});
  so.schedule.push_back({StigAxis::stigmator_y, fine, o_.fine_points});
  so.focus_min = o_.min_step;
  so.focus_max = o_.max_step;
  so.min_contrast = o_.min_contrast;
  so.max_frames = o_.max_frames - frames_used - 1;  // the final frame
  return so;
}

core::Status StigRun::apply(const control::StigmationSearch::Proposal& p) {
  // Every setting of the proposal that differs from the one in force: a line starts with the
  // other axes at their best values so far, not where the previous line ended.
  const std::pair<const char*, double> wanted[] = {
      {"stigmator_x", p.stigmator_x},
      {"stigmator_y", p.stigmator_y},
      {"wd_mm", std::isfinite(p.focus) ? curve_.wd_mm(p.focus) : kNaN}};
  for (std::size_t i = 0; i < 3; ++i) {
    const auto [name, v] = wanted[i];
    if (!std::isfinite(v) || v == in_force_[i]) continue;
    if (i == 2 && !(p.focus > focus_set_.value_or(kNaN))) {
      // The lens has play (hysteresis): every focus is approached from below (rising steps),
      // so the line's frames and the result share one side of it. The step below costs no frame.
      auto under = ctx_.set_param(name, curve_.wd_mm(p.focus - kFocusBacklashSteps));
      if (!under)
        return Error(under.error().code, "cannot set the focus: " + under.error().message());
    }
    auto ch = ctx_.set_param(name, v);
    if (!ch)
      return Error(ch.error().code, fmt::format("cannot set {}: {}", name, ch.error().message()));
    in_force_[i] = v;
  }
  if (std::isfinite(p.focus)) focus_set_ = p.focus;
  return {};
}

core::Status StigRun::verify(const control::StigmationResult& r, double s_best_seen) {
  if (auto st = apply({control::StigAxis::stigmator_x, r.stigmator_x, r.stigmator_x, r.stigmator_y,
                       o_.with_focus ? r.focus : kNaN}))
    return st;
  auto s = score_frame("result");
  if (!s) return s.error();
  const QualityVerdict qv = ctx_.quality(*last_);
  ctx_.result_metric("final_sharpness", *s);
  ctx_.result_metric("start_sharpness", s0_);
  ctx_.result_metric("best_line_sharpness", s_best_seen);
  const double fine = o_.span_pct * o_.fine_fraction / (o_.fine_points - 1) * 2;
  const bool near_start =
      std::abs(r.stigmator_x - x0_) <= fine && std::abs(r.stigmator_y - y0_) <= fine;
  std::string why;
  if (!qv.passed)
    why = "the final frame fails the quality gate: " + qv.reason;
  else if (!(*s > (1 + kImproveMargin) * s0_) && !(near_start && *s >= (1 - kImproveMargin) * s0_))
    why = fmt::format("the final frame ({:.5g}) is not sharper than the start ({:.5g})", *s, s0_);
  else if (*s < kBeatenTolerance * s_best_seen && !near_start)
    why = fmt::format("the final frame ({:.5g}) is less sharp than the best line frame ({:.5g})",
                      *s, s_best_seen);
  if (!why.empty()) return Error(Errc::failed_precondition, "the result did not verify: " + why);
  return {};
}

core::Status StigRun::run() {
  // The start frame must carry the start stigmators: set them (to the values in force), so that
  // it is scanned after any change a client made just before the run.
  if (auto st = apply({control::StigAxis::stigmator_x, x0_, x0_, y0_, kNaN})) return st;
  auto s0 = score_frame("start");
  if (!s0) return s0.error();
  s0_ = *s0;
  const QualityVerdict v0 = ctx_.quality(*last_);
  if (!v0.passed && !o_.with_focus)
    return Error(Errc::failed_precondition, "refused by the quality gate: " + v0.reason);
  double focus = kNaN;
  if (o_.with_focus) {
    if (auto st = autofocus(focus)) return st;
  }
  control::StigmationSearch search(search_options(static_cast<int>(ctx_.frames_used())), x0_, y0_,
                                   focus);
  double s_best = 0;
  while (auto p = search.next()) {
    if (auto st = apply(*p)) return st;
    auto s = score_frame(fmt::format("{} {:.2f}", control::to_string(p->axis), p->value));
    if (!s) return s.error();
    s_best = std::max(s_best, *s);
    search.observe(*s);
  }
  const control::StigmationResult r = search.result();
  ctx_.result_metric("stigmator_x", r.stigmator_x);
  ctx_.result_metric("stigmator_y", r.stigmator_y);
  if (o_.with_focus) {
    ctx_.result_metric("focus_step", r.focus);
    ctx_.result_metric("wd_mm", curve_.wd_mm(r.focus));
  }
  ctx_.result_metric("confidence", r.confidence);
  ctx_.result_metric("start_stigmator_x", x0_);
  ctx_.result_metric("start_stigmator_y", y0_);
  if (!r.ok) {
    ctx_.result_metric("frames", ctx_.frames_used());
    return Error(Errc::failed_precondition, "refused: " + r.reason);
  }
  auto st = verify(r, s_best);
  ctx_.result_metric("frames", ctx_.frames_used());
  if (st) return st;
  restorer_.keep();
  if (last_) (void)ctx_.save_frame("stigmated", *last_);
  return {};
}

core::Result<StigRunOptions> stig_options(const Params& p, bool with_focus) {
  StigRunOptions o;
  if (p.text("function") != kLeastDirectional) {
    auto fn = vision::parse_sharpness_function(p.text("function"));
    if (!fn)
      return Error(Errc::invalid_argument,
                   fmt::format("unknown score '{}': {} or a sharpness function (semservo analyze "
                               "sharpness lists them)",
                               p.text("function"), kLeastDirectional));
    o.function = *fn;
  }
  o.with_focus = with_focus;
  o.span_pct = p.number("span_pct");
  o.points = static_cast<int>(p.integer("points"));
  o.fine_points = static_cast<int>(p.integer("fine_points"));
  o.max_frames = static_cast<int>(p.integer("max_frames"));
  o.min_contrast = p.number("min_contrast");
  o.timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
  if (with_focus) {
    o.focus_span_steps = p.number("focus_span_steps");
    o.min_step = static_cast<int>(p.integer("min_step"));
    o.max_step = static_cast<int>(p.integer("max_step"));
    o.curve_z0_mm = p.number("curve_z0_mm");
    if (o.min_step + 4 > o.max_step)
      return Error(Errc::invalid_argument, fmt::format("min_step {} must be at least 4 below "
                                                       "max_step {}",
                                                       o.min_step, o.max_step));
  }
  int planned = 1 + 2 * o.points + 2 * o.fine_points + 1 + (with_focus ? 15 + o.focus_points : 0);
  if (planned > o.max_frames)
    return Error(
        Errc::invalid_argument,
        fmt::format("max_frames {} is below the {} frames the schedule needs (start, "
                    "lines of points/fine_points{}, result)",
                    o.max_frames, planned, with_focus ? ", autofocus 15, focus line" : ""));
  return o;
}

std::vector<ParamSpec> stig_param_specs(bool with_focus) {
  std::vector<ParamSpec> specs = {
      text_param("function", kLeastDirectional, {},
                 "score: least_directional (the least directional gradient energy) or a "
                 "sharpness function (semservo analyze sharpness lists them)"),
      number_param("span_pct", 50, 1, 100, "%",
                   "half-width of the first line per stigmator around the start"),
      integer_param("points", 5, 3, 15, "", "settings on each first stigmator line"),
      integer_param("fine_points", 5, 3, 15, "",
                    "settings on each second stigmator line (half-width span_pct / 4)"),
      integer_param("max_frames", with_focus ? 45 : 30, 5, 1000, "", "frame budget of the run"),
      number_param("min_contrast", 0.03, 0, 1, "",
                   "refuse when no stigmator line changes the sharpness by this fraction"),
      integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame")};
  if (with_focus) {
    specs.push_back(number_param("focus_span_steps", 1, 0.25, 20, "step",
                                 "half-width of the fine focus lines"));
    specs.push_back(integer_param("min_step", 573, 0, 4095, "step", "lowest focus step searched"));
    specs.push_back(
        integer_param("max_step", 1218, 0, 4095, "step", "highest focus step searched"));
    specs.push_back(number_param("curve_z0_mm", 10, 0.01, 1000, "mm",
                                 "curvature of the focus step -> WD curve"));
  }
  return specs;
}

template <bool WithFocus>
class StigTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    auto o = stig_options(ctx.params(), WithFocus);
    if (!o) return o.error();
    ctx.plot(
        {"sharpness", "Sharpness per frame", "iteration", {"sharpness"}, "frame", "sharpness", {}});
    StigRun run(ctx, *o);
    return run.run();
  }
};

}  // namespace

core::Status register_stigmation_tasks(TaskRegistry& reg) {
  return add_tasks(
      reg,
      {task_info<StigTask<false>>(
           "autostigmate", "set stigmator_x/y to the sharpest image by line searches (focus first)",
           TaskAccess::holds_imaging, stig_param_specs(false)),
       task_info<StigTask<true>>(
           "autofocus-stigmate",
           "autofocus (bracket law), then stigmators and fine focus by line searches",
           TaskAccess::holds_imaging, stig_param_specs(true))});
}

}  // namespace semservo::tasks
