#include "semservo/control/stigmation.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include <Eigen/Dense>

namespace semservo::control {

LinePeak fit_line_peak(const std::vector<LineSample>& samples) {
  LinePeak p;
  if (samples.empty()) return p;
  std::vector<LineSample> s = samples;
  std::sort(s.begin(), s.end(), [](const auto& a, const auto& b) { return a.x < b.x; });
  const auto best = std::max_element(
      s.begin(), s.end(), [](const auto& a, const auto& b) { return a.score < b.score; });
  const std::size_t ib = static_cast<std::size_t>(best - s.begin());
  p.best_score = best->score;
  p.lowest_score = std::min_element(s.begin(), s.end(), [](const auto& a, const auto& b) {
                     return a.score < b.score;
                   })->score;
  p.contrast = p.best_score > 0 ? (p.best_score - p.lowest_score) / p.best_score : 0;
  p.bracketed = ib > 0 && ib + 1 < s.size();
  p.x = best->x;
  if (!p.bracketed) return p;
  // The contiguous run of samples around the best one in the upper half of the score range,
  // at least the best and its two neighbours.
  const double half = p.lowest_score + 0.5 * (p.best_score - p.lowest_score);
  std::size_t a = ib - 1, b = ib + 1;
  while (a > 0 && s[a - 1].score >= half) --a;
  while (b + 1 < s.size() && s[b + 1].score >= half) ++b;
  const std::size_t n = b - a + 1;
  Eigen::MatrixXd A(static_cast<Eigen::Index>(n), 3);
  Eigen::VectorXd y(static_cast<Eigen::Index>(n));
  const double x0 = best->x;
  for (std::size_t i = 0; i < n; ++i) {
    const double u = s[a + i].x - x0;
    A.row(static_cast<Eigen::Index>(i)) << 1.0, u, u * u;
    y(static_cast<Eigen::Index>(i)) = s[a + i].score;
  }
  const Eigen::Vector3d c = A.colPivHouseholderQr().solve(y);
  if (!(c(2) < 0)) return p;
  p.x = std::clamp(x0 - c(1) / (2 * c(2)), s[a].x, s[b].x);
  return p;
}

LineSearch::LineSearch(double centre, double half_width, int points, double lo, double hi,
                       int max_extend)
    : lo_(lo), hi_(hi), extend_left_(max_extend) {
  if (!(half_width > 0) || points < 3 || !(hi > lo))
    throw std::invalid_argument("line search: needs half_width > 0, points >= 3 and lo < hi");
  spacing_ = 2 * half_width / (points - 1);
  // Shift the line inside the range rather than squeeze it.
  double first = centre - half_width;
  first = std::clamp(first, lo, std::max(lo, hi - 2 * half_width));
  for (int i = 0; i < points; ++i) {
    const double x = std::min(hi, first + i * spacing_);
    if (pending_.empty() || x > pending_.back() + 1e-9) pending_.push_back(x);
  }
  // Centre first: a short line still gets the most useful frame early.
  std::stable_partition(pending_.begin(), pending_.end(),
                        [&](double x) { return std::abs(x - centre) < 0.5 * spacing_; });
}

std::optional<double> LineSearch::next() {
  if (!pending_.empty()) return pending_.front();
  if (samples_.size() < 3 || extend_left_ <= 0) return std::nullopt;
  auto s = samples_;
  std::sort(s.begin(), s.end(), [](const auto& a, const auto& b) { return a.x < b.x; });
  const auto best = std::max_element(
      s.begin(), s.end(), [](const auto& a, const auto& b) { return a.score < b.score; });
  double x;
  if (best == s.begin())
    x = s.front().x - spacing_;
  else if (best + 1 == s.end())
    x = s.back().x + spacing_;
  else
    return std::nullopt;
  if (x < lo_ - 1e-9 || x > hi_ + 1e-9) return std::nullopt;  // the peak is at the range limit
  --extend_left_;
  pending_.push_back(x);
  return x;
}

void LineSearch::observe(double x, double score) {
  samples_.push_back({x, score});
  auto it = std::find_if(pending_.begin(), pending_.end(),
                         [&](double p) { return std::abs(p - x) < 1e-9; });
  if (it != pending_.end()) pending_.erase(it);
}

int LineSearch::frames_left() const { return static_cast<int>(pending_.size()) + extend_left_; }

const char* to_string(StigAxis a) {
  switch (a) {
    case StigAxis::focus:
      return "focus";
    case StigAxis::stigmator_x:
      return "stigmator_x";
    case StigAxis::stigmator_y:
      return "stigmator_y";
  }
  return "?";
}

StigmationSearch::StigmationSearch(StigmationOptions options, double stigmator_x,
                                   double stigmator_y, double focus)
    : opt_(std::move(options)), best_{focus, stigmator_x, stigmator_y} {
  for (const StigLine& l : opt_.schedule)
    if (l.axis == StigAxis::focus && !std::isfinite(focus))
      throw std::invalid_argument("stigmation: a focus line needs the start focus");
  start_line();
}

double StigmationSearch::value(StigAxis a) const { return best_[static_cast<int>(a)]; }

void StigmationSearch::start_line() {
  search_.reset();
  if (line_ >= opt_.schedule.size()) {
    done_ = true;
    return;
  }
  const StigLine& l = opt_.schedule[line_];
  const bool focus = l.axis == StigAxis::focus;
  // Extensions only while the frame budget leaves room for every planned frame after them.
  int planned_after = 0;
  for (std::size_t i = line_ + 1; i < opt_.schedule.size(); ++i)
    planned_after += opt_.schedule[i].points;
  const int room = opt_.max_frames - frames_ - planned_after - l.points;
  search_.emplace(value(l.axis), l.half_width, l.points, focus ? opt_.focus_min : opt_.stig_min,
                  focus ? opt_.focus_max : opt_.stig_max, std::clamp(room, 0, 2));
}

void StigmationSearch::finish_line() {
  const StigLine& l = opt_.schedule[line_];
  const LinePeak p = search_->peak();
  const int a = static_cast<int>(l.axis);
  if (std::isfinite(p.x)) best_[a] = p.x;
  last_bracketed_[a] = p.bracketed;
  last_conf_[a] = p.bracketed ? p.contrast / (p.contrast + opt_.min_contrast) : 0;
  if (l.axis != StigAxis::focus) max_stig_contrast_ = std::max(max_stig_contrast_, p.contrast);
  ++line_;
  start_line();
}

std::optional<StigmationSearch::Proposal> StigmationSearch::next() {
  while (!done_) {
    if (asked_) return asked_;
    auto x = search_->next();
    if (!x) {
      finish_line();
      continue;
    }
    Proposal p{opt_.schedule[line_].axis, *x, best_[1], best_[2], best_[0]};
    (p.axis == StigAxis::focus         ? p.focus
     : p.axis == StigAxis::stigmator_x ? p.stigmator_x
                                       : p.stigmator_y) = *x;
    asked_ = p;
    return asked_;
  }
  return std::nullopt;
}

void StigmationSearch::observe(double score) {
  if (!asked_) throw std::logic_error("stigmation: observe() without a proposal");
  if (!std::isfinite(score))
    throw std::invalid_argument("stigmation: the score of a frame must be finite");
  search_->observe(asked_->value, score);
  asked_.reset();
  ++frames_;
}

StigmationResult StigmationSearch::result() const {
  StigmationResult r;
  r.frames = frames_;
  r.focus = best_[0];
  r.stigmator_x = best_[1];
  r.stigmator_y = best_[2];
  bool seen[3] = {false, false, false};
  for (const StigLine& l : opt_.schedule) seen[static_cast<int>(l.axis)] = true;
  r.bracketed = true;
  r.confidence = 1;
  for (int a = 0; a < 3; ++a) {
    if (!seen[a]) continue;
    r.bracketed = r.bracketed && last_bracketed_[a];
    if (a > 0) r.confidence = std::min(r.confidence, last_conf_[a]);
  }
  if (max_stig_contrast_ < opt_.min_contrast) {
    r.reason = "the sharpness does not change with the stigmators (best line contrast " +
               std::to_string(100 * max_stig_contrast_) + " %, needed " +
               std::to_string(100 * opt_.min_contrast) +
               " %): a featureless field, or a texture without the detail the probe shape changes";
    return r;
  }
  if (!r.bracketed) {
    for (int a = 0; a < 3; ++a)
      if (seen[a] && !last_bracketed_[a]) {
        r.reason = std::string("the last ") + to_string(static_cast<StigAxis>(a)) +
                   " line did not bracket its peak (the best setting lies at the end of the "
                   "searched range)";
        break;
      }
    return r;
  }
  r.ok = true;
  return r;
}

}  // namespace semservo::control
