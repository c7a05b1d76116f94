// The autofocus base, the thesis' visual-servoing law (algorithm 1) and its search baseline.
#include "semservo/control/autofocus.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>
#include <string>

namespace semservo::control {

namespace {
constexpr int kMaxFocusStep = 4095;

std::string fmt_double(double v, int digits = 3) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*g", digits, v);
  return buf;
}
}  // namespace

std::string_view to_string(AutofocusMethod m) {
  switch (m) {
    case AutofocusMethod::visual_servo:
      return "visual_servo";
    case AutofocusMethod::search:
      return "search";
    case AutofocusMethod::bracket_fit:
      return "bracket_fit";
    case AutofocusMethod::thesis_servo:
      return "thesis_servo";
  }
  return "?";
}

std::optional<AutofocusMethod> parse_autofocus_method(std::string_view name) {
  if (name == "visual_servo" || name == "servo") return AutofocusMethod::visual_servo;
  if (name == "thesis_servo" || name == "thesis") return AutofocusMethod::thesis_servo;
  if (name == "search") return AutofocusMethod::search;
  if (name == "bracket_fit" || name == "fit") return AutofocusMethod::bracket_fit;
  return std::nullopt;
}

std::string_view to_string(AutofocusStatus s) {
  switch (s) {
    case AutofocusStatus::running:
      return "running";
    case AutofocusStatus::converged:
      return "converged";
    case AutofocusStatus::failed:
      return "failed";
  }
  return "?";
}

// ---------------------------------------------------------------------------------------------
AutofocusLaw::AutofocusLaw(AutofocusCommonOptions common) : common_(std::move(common)) {
  if (common_.min_step < 0 || common_.max_step > kMaxFocusStep ||
      common_.min_step >= common_.max_step)
    throw std::invalid_argument("autofocus: focus range [" + std::to_string(common_.min_step) +
                                ", " + std::to_string(common_.max_step) +
                                "] must lie in [0, 4095] with min < max");
  if (common_.max_frames < 1) throw std::invalid_argument("autofocus: max_frames must be >= 1");
  if (!std::isfinite(common_.snr_floor_db))
    throw std::invalid_argument("autofocus: snr_floor_db must be finite");
}

FocusProposal AutofocusLaw::next() {
  if (done()) return {result_.status, result_.focus_step, ScanMode::normal};
  if (static_cast<int>(history_.size()) >= common_.max_frames) {
    const int b = best_sample();
    const int step = b >= 0 ? history_[b].focus_step : -1;
    finish(AutofocusStatus::converged, step, b >= 0 ? bracket_confidence(step) : 0, NAN,
           "frame budget of " + std::to_string(common_.max_frames) + " spent");
    return {result_.status, result_.focus_step, ScanMode::normal};
  }
  FocusProposal p = propose();
  if (p.status != AutofocusStatus::running || done())
    return {result_.status, result_.focus_step, ScanMode::normal};
  p.focus_step = clamp_step(p.focus_step);
  proposed_ = true;
  return p;
}

void AutofocusLaw::observe(int focus_step, double sharpness, double snr_db) {
  if (done()) throw std::logic_error("autofocus: observe() after the run ended");
  if (focus_step < 0 || focus_step > kMaxFocusStep)
    throw std::invalid_argument("autofocus: focus step " + std::to_string(focus_step) +
                                " is outside [0, 4095]");
  if (!std::isfinite(sharpness))
    throw std::invalid_argument("autofocus: sharpness at step " + std::to_string(focus_step) +
                                " is not finite");
  proposed_ = false;
  history_.push_back({focus_step, sharpness, std::isfinite(snr_db) ? snr_db : -1e9});
  result_.frames = static_cast<int>(history_.size());
  on_observe(history_.back());
}

double AutofocusLaw::max_snr_db() const {
  double m = -std::numeric_limits<double>::infinity();
  for (const auto& s : history_) m = std::max(m, s.snr_db);
  return m;
}

bool AutofocusLaw::refuse_if_no_signal() {
  if (history_.empty() || max_snr_db() >= common_.snr_floor_db) return true;
  finish(AutofocusStatus::failed, -1, 0, NAN,
         "no signal: the best of " + std::to_string(history_.size()) + " frames has SNR " +
             fmt_double(max_snr_db()) + " dB, below the floor of " +
             fmt_double(common_.snr_floor_db) + " dB");
  return false;
}

void AutofocusLaw::finish(AutofocusStatus status, int step, double confidence, double step_sigma,
                          std::string reason) {
  if (status == AutofocusStatus::converged && !history_.empty() &&
      max_snr_db() < common_.snr_floor_db) {
    refuse_if_no_signal();
    return;
  }
  result_.status = status;
  result_.focus_step = step;
  result_.confidence = std::clamp(confidence, 0.0, 1.0);
  result_.step_sigma = step_sigma;
  result_.frames = static_cast<int>(history_.size());
  result_.reason = std::move(reason);
  result_.wd_mm = step >= 0 ? wd_mm(step) : NAN;
}

int AutofocusLaw::best_sample() const {
  int best = -1;
  for (std::size_t i = 0; i < history_.size(); ++i)
    if (best < 0 || history_[i].sharpness > history_[best].sharpness) best = static_cast<int>(i);
  return best;
}

double AutofocusLaw::bracket_confidence(int step) const {
  if (history_.empty()) return 0;
  double s_at = -std::numeric_limits<double>::infinity(), s_min = s_at * -1;
  int below = -1, above = -1;
  double s_below = 0, s_above = 0;
  for (const auto& h : history_) {
    s_min = std::min(s_min, h.sharpness);
    if (h.focus_step == step) s_at = std::max(s_at, h.sharpness);
    if (h.focus_step < step && (below < 0 || h.focus_step > below)) {
      below = h.focus_step;
      s_below = h.sharpness;
    }
    if (h.focus_step > step && (above < 0 || h.focus_step < above)) {
      above = h.focus_step;
      s_above = h.sharpness;
    }
  }
  if (!std::isfinite(s_at)) return 0;
  const double range = common_.max_step - common_.min_step;
  const double gl = below >= 0 ? step - below : range, gr = above >= 0 ? above - step : range;
  double conf = std::min(1.0, 4.0 / (gl + gr));  // bracket of width <= 2 steps each side
  if ((below >= 0 && s_below > s_at) || (above >= 0 && s_above > s_at)) conf *= 0.5;
  const double rise = s_min > 0 ? s_at / s_min - 1 : 1;
  return conf * std::clamp(rise / 0.1, 0.0, 1.0);
}

int AutofocusLaw::clamp_step(double step) const {
  if (!std::isfinite(step)) return common_.min_step;
  return static_cast<int>(std::clamp(std::lround(step), static_cast<long>(common_.min_step),
                                     static_cast<long>(common_.max_step)));
}

double AutofocusLaw::wd_mm(double step) const {
  return common_.wd_mm_of_step ? common_.wd_mm_of_step(step) : NAN;
}

// ---------------------------------------------------------------------------------------------
VisualServoAutofocus::VisualServoAutofocus(AutofocusCommonOptions common,
                                           VisualServoOptions options)
    : AutofocusLaw(std::move(common)), opt_(options) {
  if (!common_.wd_mm_of_step)
    throw std::invalid_argument(
        "visual-servo autofocus: needs the focus curve (wd_mm_of_step) for L_z = -1/Z");
  if (!(opt_.alpha > 0)) throw std::invalid_argument("visual-servo autofocus: alpha must be > 0");
  if (opt_.max_frames < 2)
    throw std::invalid_argument("visual-servo autofocus: max_frames must be >= 2");
  next_step_ = opt_.start_step >= 0 ? opt_.start_step : common_.min_step;
  if (next_step_ < common_.min_step || next_step_ > common_.max_step)
    throw std::invalid_argument("visual-servo autofocus: start step " + std::to_string(next_step_) +
                                " is outside the focus range");
  direction_ = next_step_ >= common_.max_step ? -1 : +1;
}

FocusProposal VisualServoAutofocus::propose() {
  if (static_cast<int>(history_.size()) >= opt_.max_frames) {
    const int b = best_sample();
    finish(
        AutofocusStatus::converged, history_[b].focus_step,
        bracket_confidence(history_[b].focus_step), NAN,
        "frame budget of " + std::to_string(opt_.max_frames) + " spent before T2 stopped the law");
    return {result_.status, result_.focus_step, ScanMode::normal};
  }
  return {AutofocusStatus::running, next_step_, ScanMode::normal};
}

void VisualServoAutofocus::on_observe(const FocusSample& s) {
  const std::size_t n = history_.size();
  if (n == 1) {  // algorithm 1, lines 2-4 and 6: S0, then F_new = F + 1
    s0_ = s.sharpness > 0 ? s.sharpness : 1e-12;
    trace_.push_back({s.focus_step, s.sharpness, opt_.alpha, 0});
    next_step_ = clamp_step(s.focus_step + direction_);
    return;
  }
  const FocusSample& p = history_[n - 2];
  const double d_s = s.sharpness - p.sharpness;
  const int d_f = s.focus_step - p.focus_step;
  // Driving direction: the sign of the sharpness gradient (the unit vector of eq. 4.18).
  if (d_f != 0 && std::abs(d_s) > opt_.direction_deadband * std::max(std::abs(p.sharpness), 1e-12))
    direction_ = (d_s * d_f > 0) ? +1 : -1;
  const double ratio = s0_ / std::max(s.sharpness, 1e-12);
  const double lambda = ratio < 1 ? opt_.alpha * ratio * ratio : opt_.alpha;  // eq. 4.19
  const double c = lambda * direction_;                                       // eq. 4.18
  const double z = wd_mm(s.focus_step), z_prev = wd_mm(p.focus_step);
  const double d_z = z - z_prev;
  double t2 = 0;  // eq. 4.21-4.22 with L_z = -1/Z; undefined on the plateaus of the curve
  if (std::abs(d_z) > 1e-12 && z > 0) t2 = (d_s / d_z) * (-1.0 / z);
  trace_.push_back({s.focus_step, s.sharpness, lambda, t2});

  if (refining_) {
    if (s.sharpness > refine_best_s_) {
      refine_dir_ = s.focus_step > refine_best_ ? +1 : -1;
      refine_best_ = s.focus_step;
      refine_best_s_ = s.sharpness;
      refine_tried_ = 0;
    }
    plan_refinement();
    return;
  }
  const double best_s = std::max(s.sharpness, p.sharpness);
  if (t2 < opt_.stop_limit &&
      (opt_.min_gain_to_stop <= 0 || best_s >= opt_.min_gain_to_stop * s0_)) {
    const int best = (opt_.return_sharper_of_last_two && p.sharpness > s.sharpness) ? p.focus_step
                                                                                    : s.focus_step;
    // The peak lies between the sharper frame's nearest visited neighbours: when either is
    // further than refine_to_steps, search there before stopping.
    int gap = 0;
    for (int side : {-1, +1}) {
      int g = common_.max_step - common_.min_step;
      for (const auto& h : history_)
        if ((h.focus_step - best) * side > 0) g = std::min(g, std::abs(h.focus_step - best));
      if ((best + side * g) >= common_.min_step && (best + side * g) <= common_.max_step)
        gap = std::max(gap, g);
    }
    if (opt_.refine_to_steps > 0 && gap > opt_.refine_to_steps) {
      refining_ = true;
      refine_best_ = best;
      refine_best_s_ = best == s.focus_step ? s.sharpness : p.sharpness;
      // Start at half the last stride (at least 2 steps), at most half the widest gap, towards
      // the side the law came from (the peak was passed).
      refine_h_ =
          std::max(opt_.refine_to_steps, std::min(0.5 * gap, std::max(2.0, 0.5 * std::abs(d_f))));
      refine_dir_ = d_f > 0 ? -1 : +1;
      refine_tried_ = 0;
      refine_t2_ = t2;
      plan_refinement();
      return;
    }
    finish(AutofocusStatus::converged, best, bracket_confidence(best), NAN,
           "secondary task T2 = " + fmt_double(t2) + " fell below " + fmt_double(opt_.stop_limit));
    return;
  }
  double move = c + t2;  // eq. 4.23
  const double mag = std::clamp(std::abs(move), 1.0, opt_.alpha);
  move = std::copysign(mag, move == 0 ? static_cast<double>(direction_) : move);
  int next = clamp_step(s.focus_step + move);
  if (next == s.focus_step) {  // at an end of the range: turn round
    if (++boundary_hits_ >= 3) {
      const int b = best_sample();
      finish(AutofocusStatus::converged, history_[b].focus_step,
             0.5 * bracket_confidence(history_[b].focus_step), NAN,
             "stopped at the end of the focus range without T2 crossing the stop limit");
      return;
    }
    // Turn round with the law's own stride: a one-step turn at the flat end of the curve
    // (where the noise sets the gradient's sign) bounced between the last two steps until
    // the boundary count ended the run there.
    direction_ = -direction_;
    next = clamp_step(s.focus_step + direction_ * mag);
  }
  next_step_ = next;
}

void VisualServoAutofocus::plan_refinement() {
  // Compass search around the sharpest frame: try one side at the current stride, then the
  // other; when both are worse, halve the stride; stop once both sides are worse at
  // refine_to_steps. Steps seen before are not scanned again.
  for (int guard = 0; guard < 1000; ++guard) {
    int cand;
    if (refine_tried_ == 0) {
      cand = refine_best_ + refine_dir_ * static_cast<int>(std::lround(refine_h_));
      refine_tried_ = 1;
    } else if (refine_tried_ == 1) {
      cand = refine_best_ - refine_dir_ * static_cast<int>(std::lround(refine_h_));
      refine_tried_ = 2;
    } else {
      if (refine_h_ <= opt_.refine_to_steps) {
        finish(AutofocusStatus::converged, refine_best_, bracket_confidence(refine_best_), NAN,
               "secondary task T2 = " + fmt_double(refine_t2_) + " fell below " +
                   fmt_double(opt_.stop_limit) + "; refined around the peak down to " +
                   fmt_double(refine_h_) + "-step strides");
        return;
      }
      refine_h_ = std::max(opt_.refine_to_steps, 0.5 * refine_h_);
      refine_tried_ = 0;
      continue;
    }
    if (cand < common_.min_step || cand > common_.max_step || cand == refine_best_) continue;
    double known = -std::numeric_limits<double>::infinity();
    for (const auto& h : history_)
      if (h.focus_step == cand) known = std::max(known, h.sharpness);
    if (!std::isfinite(known)) {
      next_step_ = cand;
      return;
    }
    if (known > refine_best_s_) {
      refine_dir_ = cand > refine_best_ ? +1 : -1;
      refine_best_ = cand;
      refine_best_s_ = known;
      refine_tried_ = 0;
    }
  }
  finish(AutofocusStatus::converged, refine_best_, bracket_confidence(refine_best_), NAN,
         "refinement did not settle");
}

// ---------------------------------------------------------------------------------------------
ThesisServoAutofocus::ThesisServoAutofocus(AutofocusCommonOptions common,
                                           ThesisServoOptions options)
    : AutofocusLaw(std::move(common)), opt_(options) {
  if (!common_.wd_mm_of_step)
    throw std::invalid_argument(
        "thesis visual-servo autofocus: needs the focus curve (wd_mm_of_step) for L_z = -1/Z");
  if (!(opt_.alpha > 0))
    throw std::invalid_argument("thesis visual-servo autofocus: alpha must be > 0");
  if (opt_.max_frames < 2)
    throw std::invalid_argument("thesis visual-servo autofocus: max_frames must be >= 2");
  next_step_ = opt_.start_step >= 0 ? opt_.start_step : common_.min_step;
  if (next_step_ < common_.min_step || next_step_ >= common_.max_step)
    throw std::invalid_argument("thesis visual-servo autofocus: start step " +
                                std::to_string(next_step_) +
                                " must lie in the focus range, below its upper end");
  f_prev_ = next_step_;  // algorithm 1, line 4
}

FocusProposal ThesisServoAutofocus::propose() {
  if (static_cast<int>(history_.size()) >= opt_.max_frames) {
    const int b = best_sample();
    finish(
        AutofocusStatus::failed, history_[b].focus_step, 0, NAN,
        "frame budget of " + std::to_string(opt_.max_frames) + " spent before T2 stopped the law");
    return {result_.status, result_.focus_step, ScanMode::normal};
  }
  return {AutofocusStatus::running, next_step_, ScanMode::normal};
}

void ThesisServoAutofocus::on_observe(const FocusSample& s) {
  const std::size_t n = history_.size();
  if (n == 1) {  // lines 2-3 and 6: S0 at the start step, then F_new = F + 1
    s0_ = s.sharpness > 0 ? s.sharpness : 1e-12;
    trace_.push_back({s.focus_step, s.sharpness, opt_.alpha, 0});
    next_step_ = clamp_step(s.focus_step + 1);
    return;
  }
  const FocusSample& p = history_[n - 2];
  const double d_s = s.sharpness - p.sharpness;
  const int d_f = s.focus_step - p.focus_step;
  if (d_f != 0 && d_s != 0) direction_ = d_s * d_f > 0 ? +1 : -1;  // grad S / |grad S|
  const double ratio = s0_ / std::max(s.sharpness, 1e-12);
  const double lambda = ratio < 1 ? opt_.alpha * ratio * ratio : opt_.alpha;  // eq. 4.19
  const double z = wd_mm(s.focus_step), d_z = z - wd_mm(p.focus_step);
  const bool z_moved = std::abs(d_z) > 1e-12 && z > 0;
  const double t2 = z_moved ? (d_s / d_z) * (-1.0 / z) : 0;  // eq. 4.21-4.22
  trace_.push_back({s.focus_step, s.sharpness, lambda, t2});
  if (z_moved && t2 < opt_.stop_limit) {  // lines 13-15: best focus <- F_prev
    finish(AutofocusStatus::converged, s.focus_step, bracket_confidence(s.focus_step), NAN,
           "secondary task T2 = " + fmt_double(t2) + " fell below " + fmt_double(opt_.stop_limit));
    return;
  }
  const double f_new =
      std::clamp(f_prev_ + lambda * direction_ + t2,  // eq. 4.23, line 12
                 static_cast<double>(common_.min_step), static_cast<double>(common_.max_step));
  const int next = clamp_step(f_new);
  if (next == s.focus_step && (next == common_.min_step || next == common_.max_step)) {
    const int b = best_sample();
    finish(AutofocusStatus::failed, history_[b].focus_step, 0, NAN,
           "driven to the end of the focus range (step " + std::to_string(next) +
               ") without T2 falling below " + fmt_double(opt_.stop_limit));
    return;
  }
  f_prev_ = f_new;  // line 17
  next_step_ = next;
}

// ---------------------------------------------------------------------------------------------
SearchAutofocus::SearchAutofocus(AutofocusCommonOptions common, SearchOptions options)
    : AutofocusLaw(std::move(common)), opt_(std::move(options)) {
  if (opt_.steps.empty()) throw std::invalid_argument("search autofocus: no pass steps");
  for (int s : opt_.steps)
    if (s < 1) throw std::invalid_argument("search autofocus: pass steps must be >= 1");
  if (opt_.sub_regions < 1)
    throw std::invalid_argument("search autofocus: sub_regions must be >= 1");
  lo_ = common_.min_step;
  hi_ = common_.max_step;
  plan_pass();
}

void SearchAutofocus::plan_pass() {
  const int s = opt_.steps[pass_];
  queue_.clear();
  for (int f = lo_; f <= hi_; f += s) queue_.push_back(f);
  if (queue_.back() != hi_) queue_.push_back(hi_);
  queue_pos_ = 0;
  pass_begin_ = history_.size();
}

FocusProposal SearchAutofocus::propose() {
  return {AutofocusStatus::running, queue_[std::min(queue_pos_, queue_.size() - 1)],
          ScanMode::normal};
}

void SearchAutofocus::on_observe(const FocusSample&) {
  if (++queue_pos_ < queue_.size()) return;
  std::size_t b = pass_begin_;
  for (std::size_t i = pass_begin_; i < history_.size(); ++i)
    if (history_[i].sharpness > history_[b].sharpness) b = i;
  const int best = history_[b].focus_step;
  if (pass_ == 0 && !refuse_if_no_signal()) return;
  if (pass_ + 1 >= opt_.steps.size()) {
    finish(AutofocusStatus::converged, best, bracket_confidence(best), NAN,
           "maximum of the final pass at step " + std::to_string(opt_.steps.back()));
    return;
  }
  const int s = opt_.steps[pass_];
  const double width = static_cast<double>(hi_ - lo_) / opt_.sub_regions;
  const int q =
      width > 0 ? std::min(opt_.sub_regions - 1, static_cast<int>((best - lo_) / width)) : 0;
  const int lo = static_cast<int>(std::floor(lo_ + q * width)) - s;
  const int hi = static_cast<int>(std::ceil(lo_ + (q + 1) * width)) + s;
  lo_ = std::max(common_.min_step, lo);
  hi_ = std::min(common_.max_step, hi);
  ++pass_;
  plan_pass();
}

// ---------------------------------------------------------------------------------------------
std::unique_ptr<AutofocusLaw> make_autofocus_law(AutofocusMethod method,
                                                 AutofocusCommonOptions common) {
  switch (method) {
    case AutofocusMethod::visual_servo:
      return std::make_unique<VisualServoAutofocus>(std::move(common));
    case AutofocusMethod::search:
      return std::make_unique<SearchAutofocus>(std::move(common));
    case AutofocusMethod::bracket_fit:
      return std::make_unique<BracketFitAutofocus>(std::move(common));
    case AutofocusMethod::thesis_servo:
      return std::make_unique<ThesisServoAutofocus>(std::move(common));
  }
  throw std::invalid_argument("unknown autofocus method");
}

AutofocusResult run_autofocus(AutofocusLaw& law, const FocusProbe& probe) {
  for (;;) {
    const FocusProposal p = law.next();
    if (p.status != AutofocusStatus::running) return law.result();
    const FocusSample s = probe(p.focus_step, p.scan_mode);
    law.observe(s.focus_step, s.sharpness, s.snr_db);
  }
}

}  // namespace semservo::control
