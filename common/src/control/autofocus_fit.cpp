// Our autofocus: a coarse bracket, then a Lorentzian-plus-floor peak model refitted as frames
// arrive. Why a Lorentzian: for a texture with correlation length l blurred by a Gaussian of
// sigma = c |F - F0|, the image variance falls as l^2 / (l^2 + 2 sigma^2), i.e. a Lorentzian in
// the focus step on top of the noise variance; normalised variance divides both by the mean.
#include <algorithm>
#include <cmath>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>

#include <Eigen/Dense>

#include "semservo/control/autofocus.hpp"

namespace semservo::control {

namespace {

struct Lin2 {
  double b = 0, a = 0, cost = std::numeric_limits<double>::infinity();
};

struct Point {
  double x, s;
};

/// A centre of symmetry is refused when a frame nearer to it than the sharpest frame, by more
/// than kCentrePlaySteps (the lens play and the step rounding), scores below the sharpest by more
/// than kCentreContradiction (far beyond the score noise and a slow drift in time): a symmetric
/// peak falls off with the distance from its centre, so such a frame contradicts that centre.
constexpr double kCentrePlaySteps = 1.0;
constexpr double kCentreContradiction = 0.1;

/// For fixed (x0, w), the best floor b >= 0 and amplitude a > 0 in relative least squares.
Lin2 solve_linear(const std::vector<Point>& pts, double x0, double w) {
  double s11 = 0, s12 = 0, s22 = 0, t1 = 0, t2 = 0;
  for (const auto& p : pts) {
    const double v = 1.0 / std::max(std::abs(p.s), 1e-12);
    const double u = (p.x - x0) / w;
    const double g = 1.0 / (1.0 + u * u);
    const double v2 = v * v;
    s11 += v2;
    s12 += v2 * g;
    s22 += v2 * g * g;
    t1 += v2 * p.s;
    t2 += v2 * g * p.s;
  }
  Lin2 r;
  const double det = s11 * s22 - s12 * s12;
  if (std::abs(det) > 1e-300) {
    r.b = (s22 * t1 - s12 * t2) / det;
    r.a = (s11 * t2 - s12 * t1) / det;
  }
  if (!(r.b >= 0)) {  // no floor: amplitude alone
    r.b = 0;
    r.a = s22 > 0 ? t2 / s22 : 0;
  }
  if (!(r.a > 0)) return Lin2{};
  double cost = 0;
  for (const auto& p : pts) {
    const double u = (p.x - x0) / w;
    const double e = (p.s - r.b - r.a / (1 + u * u)) / std::max(std::abs(p.s), 1e-12);
    cost += e * e;
  }
  r.cost = cost;
  return r;
}

/// The best (x0, w) of the variable-projection grid: every candidate x0 times 28 widths from
/// 0.7 min_dx to 3 x_range, each with its best floor and amplitude.
struct GridStart {
  double cost = std::numeric_limits<double>::infinity();
  double x0 = 0, w = 1;
};

GridStart grid_start(const std::vector<Point>& pts, const std::vector<double>& grid, double min_dx,
                     double x_range) {
  GridStart best;
  const int n_w = 28;
  const double w_lo = 0.7 * min_dx, w_hi = 3.0 * x_range;
  for (int iw = 0; iw < n_w; ++iw) {
    const double w = w_lo * std::pow(w_hi / w_lo, iw / (n_w - 1.0));
    for (double x0 : grid) {
      const Lin2 r = solve_linear(pts, x0, w);
      if (r.cost < best.cost) {
        best.cost = r.cost;
        best.x0 = x0;
        best.w = w;
      }
    }
  }
  return best;
}

/// Relative residuals of b + a / (1 + ((x - x0) / w)^2), q = (b, a, x0, log w), and their
/// Jacobian when asked.
void lorentz_residuals(const std::vector<Point>& pts, const Eigen::Vector4d& q, Eigen::VectorXd& r,
                       Eigen::MatrixXd* jac) {
  const auto n = static_cast<Eigen::Index>(pts.size());
  r.resize(n);
  if (jac) jac->resize(n, 4);
  const double w = std::exp(q[3]);
  for (Eigen::Index i = 0; i < n; ++i) {
    const auto& x = pts[static_cast<std::size_t>(i)];
    const double v = 1.0 / std::max(std::abs(x.s), 1e-12);
    const double u = (x.x - q[2]) / w;
    const double g = 1.0 / (1 + u * u);
    r[i] = (x.s - q[0] - q[1] * g) * v;
    if (jac) {
      const double dg_du = -2 * u * g * g;  // d model / d(b, a, x0, log w), negated, weighted
      (*jac)(i, 0) = -v;
      (*jac)(i, 1) = -g * v;
      (*jac)(i, 2) = -q[1] * dg_du * (-1.0 / w) * v;
      (*jac)(i, 3) = -q[1] * dg_du * (-u) * v;
    }
  }
}

/// The four parameters after Levenberg-Marquardt, their cost and the Jacobian there.
struct LorentzFit {
  Eigen::Vector4d p;
  double cost = 0;
  Eigen::MatrixXd jac;
};

/// Levenberg-Marquardt from the grid start, x0 kept in [x_lo, x_hi] and w in
/// [0.3 min_dx, 5 x_range].
LorentzFit refine_lorentzian(const std::vector<Point>& pts, const GridStart& start, double x_lo,
                             double x_hi, double min_dx, double x_range) {
  const Lin2 lin = solve_linear(pts, start.x0, start.w);
  LorentzFit fit;
  Eigen::Vector4d& p = fit.p;
  Eigen::MatrixXd& jac = fit.jac;
  p = Eigen::Vector4d(lin.b, lin.a, start.x0, std::log(start.w));
  Eigen::VectorXd r;
  lorentz_residuals(pts, p, r, &jac);
  double cost = r.squaredNorm();
  double mu = 1e-3;
  for (int it = 0; it < 50; ++it) {
    const Eigen::Matrix4d h = jac.transpose() * jac;
    const Eigen::Vector4d g = jac.transpose() * r;
    Eigen::Matrix4d hd = h;
    for (int k = 0; k < 4; ++k) hd(k, k) += mu * std::max(h(k, k), 1e-12);
    const Eigen::Vector4d step = hd.ldlt().solve(-g);
    Eigen::Vector4d q = p + step;
    q[0] = std::max(q[0], 0.0);
    q[1] = std::max(q[1], 1e-12);
    q[2] = std::clamp(q[2], x_lo, x_hi);
    q[3] = std::clamp(q[3], std::log(0.3 * min_dx), std::log(5.0 * x_range));
    Eigen::VectorXd rq;
    lorentz_residuals(pts, q, rq, nullptr);
    const double cq = rq.squaredNorm();
    if (cq < cost) {
      p = q;
      cost = cq;
      lorentz_residuals(pts, p, r, &jac);
      mu = std::max(mu / 3, 1e-9);
      if (step.norm() < 1e-9) break;
    } else {
      mu *= 4;
      if (mu > 1e8) break;
    }
  }
  fit.cost = cost;
  return fit;
}

/// The step F in [min_step, max_step] where the monotonic x(F) equals x, by bisection.
double step_of_x(const std::function<double(double)>& xf, int min_step, int max_step, double x) {
  double lo = min_step, hi = max_step;
  const bool rising = xf(hi) > xf(lo);
  for (int it = 0; it < 60; ++it) {
    const double mid = 0.5 * (lo + hi);
    if ((xf(mid) < x) == rising)
      lo = mid;
    else
      hi = mid;
  }
  return 0.5 * (lo + hi);
}

/// Where the first fine triple goes: the Gaussian interpolation (a parabola in log S) of the
/// sharpest coarse sample `b` and its nearest neighbours either side, a quarter spacing inside
/// the range when the maximum sits at an end.
double coarse_peak_centre(const std::vector<FocusSample>& history, int b, double spacing) {
  const int fb = history[b].focus_step;
  double left = -1, right = -1;
  int f_left = -1, f_right = -1;
  for (const auto& h : history) {
    if (h.focus_step < fb && (f_left < 0 || h.focus_step > f_left))
      f_left = h.focus_step, left = h.sharpness;
    if (h.focus_step > fb && (f_right < 0 || h.focus_step < f_right))
      f_right = h.focus_step, right = h.sharpness;
  }
  double c = fb;
  if (f_left >= 0 && f_right >= 0) {
    const double la = std::log(std::max(left, 1e-12)),
                 lb = std::log(std::max(history[b].sharpness, 1e-12)),
                 lc = std::log(std::max(right, 1e-12));
    const double denom = la - 2 * lb + lc;
    if (denom < 0)
      c = fb + std::clamp(0.5 * (la - lc) / denom, -0.5, 0.5) * 0.5 * (f_right - f_left);
  } else if (f_left >= 0) {
    c = fb - 0.25 * spacing;  // maximum at the upper end of the range
  } else if (f_right >= 0) {
    c = fb + 0.25 * spacing;
  }
  return c;
}

}  // namespace

double BracketFitAutofocus::PeakModel::operator()(double f) const {
  const double x = x_of_step ? x_of_step(f) : f;
  const double u = (x - x0) / wx;
  return b + a / (1 + u * u);
}

BracketFitAutofocus::PeakModel BracketFitAutofocus::fit_peak_model(
    const std::vector<FocusSample>& samples, int min_step, int max_step, double rel_noise_floor,
    const std::function<double(double)>& x_of_step) {
  PeakModel m;
  m.x_of_step = x_of_step;
  if (samples.size() < 3 || max_step <= min_step) return m;
  auto xf = [&](double f) { return x_of_step ? x_of_step(f) : f; };
  std::vector<Point> pts;
  for (const auto& s : samples) pts.push_back({xf(s.focus_step), s.sharpness});
  // Candidate peak positions: every step of the range, mapped to x.
  std::vector<double> grid;
  double min_dx = std::numeric_limits<double>::infinity();
  for (int f = min_step; f <= max_step; ++f) {
    grid.push_back(xf(f));
    if (f > min_step) {
      const double dx = std::abs(grid.back() - grid[grid.size() - 2]);
      if (dx > 0) min_dx = std::min(min_dx, dx);
    }
  }
  const double x_lo = std::min(grid.front(), grid.back()),
               x_hi = std::max(grid.front(), grid.back());
  const double x_range = x_hi - x_lo;
  if (!(x_range > 0) || !std::isfinite(min_dx)) return m;
  // Variable projection over (x0, w) on a grid, then Gauss-Newton on all four parameters.
  const GridStart start = grid_start(pts, grid, min_dx, x_range);
  if (!std::isfinite(start.cost)) return m;
  const auto n = static_cast<Eigen::Index>(pts.size());
  LorentzFit fit = refine_lorentzian(pts, start, x_lo, x_hi, min_dx, x_range);
  const Eigen::Vector4d& p = fit.p;
  const double cost = fit.cost;
  const Eigen::MatrixXd& jac = fit.jac;
  m.b = p[0];
  m.a = p[1];
  m.x0 = p[2];
  m.wx = std::exp(p[3]);
  // Back to steps: invert the monotonic x(F) by bisection.
  m.f0 = step_of_x(xf, min_step, max_step, m.x0);
  const double h_step = 0.5;
  const double dxdf =
      std::abs(xf(std::min(m.f0 + h_step, double(max_step))) -
               xf(std::max(m.f0 - h_step, double(min_step)))) /
      (std::min(m.f0 + h_step, double(max_step)) - std::max(m.f0 - h_step, double(min_step)));
  m.w = dxdf > 0 ? m.wx / dxdf : m.wx;
  m.rel_rms = std::sqrt(cost / static_cast<double>(n));
  // Covariance: residual scale from the fit when it has spare degrees of freedom, never below
  // the measurement noise floor.
  const double dof = static_cast<double>(n) - 4;
  const double s2 = std::max(dof > 0 ? cost / dof : 0.0, rel_noise_floor * rel_noise_floor);
  const Eigen::Matrix4d h = jac.transpose() * jac;
  Eigen::FullPivLU<Eigen::Matrix4d> lu(h);
  if (lu.rank() == 4) {
    const Eigen::Matrix4d cov = s2 * lu.inverse();
    m.sigma_f0 = (cov(2, 2) > 0 && dxdf > 0) ? std::sqrt(cov(2, 2)) / dxdf
                                             : std::numeric_limits<double>::infinity();
  }
  m.ok = true;
  return m;
}

BracketFitAutofocus::BracketFitAutofocus(AutofocusCommonOptions common, BracketFitOptions options)
    : AutofocusLaw(std::move(common)), opt_(options) {
  if (opt_.coarse_points < 3)
    throw std::invalid_argument("bracket-fit autofocus: coarse_points must be >= 3");
  if (opt_.max_frames < opt_.coarse_points + 1)
    throw std::invalid_argument("bracket-fit autofocus: max_frames must exceed coarse_points");
  if (opt_.min_pair_spacing < 1)
    throw std::invalid_argument("bracket-fit autofocus: min_pair_spacing must be >= 1");
  if (!(opt_.pair_shrink > 0 && opt_.pair_shrink < 1))
    throw std::invalid_argument("bracket-fit autofocus: pair_shrink must lie in (0, 1)");
  const double span = common_.max_step - common_.min_step;
  // The ends are included so that a peak near either end is seen from both sides.
  for (int i = 0; i < opt_.coarse_points; ++i)
    coarse_.push_back(clamp_step(common_.min_step + i * span / (opt_.coarse_points - 1)));
  spacing_ = span / (opt_.coarse_points - 1);
}

bool BracketFitAutofocus::observed(int step) const {
  return std::any_of(history_.begin(), history_.end(),
                     [&](const FocusSample& s) { return s.focus_step == step; });
}

FocusProposal BracketFitAutofocus::propose() {
  const std::size_t n = history_.size();
  if (n < coarse_.size()) return {AutofocusStatus::running, coarse_[n], mode()};
  if (static_cast<int>(n) >= budget() || pending_.empty()) {
    finish_fine("frame budget of " + std::to_string(budget()) + " spent");
    return {result_.status, result_.focus_step, mode()};
  }
  const int step = pending_.front();
  pending_.erase(pending_.begin());
  return {AutofocusStatus::running, step, mode()};
}

int BracketFitAutofocus::budget() const {
  return opt_.max_frames + (densified_ ? opt_.coarse_points + 1 : 0) + extra_granted_;
}

void BracketFitAutofocus::on_observe(const FocusSample&) {
  const std::size_t n = history_.size();
  if (n < coarse_.size()) return;
  if (n == coarse_.size()) {
    double lo = history_[0].sharpness, hi = lo;
    for (const auto& h : history_) {
      lo = std::min(lo, h.sharpness);
      hi = std::max(hi, h.sharpness);
    }
    const bool flat = !(lo > 0) || hi < opt_.min_peak_ratio * lo;
    // A coarse maximum that hardly stands above the median may be noise: refine the grid.
    std::vector<double> sorted;
    for (const auto& h : history_) sorted.push_back(h.sharpness);
    std::nth_element(sorted.begin(), sorted.begin() + sorted.size() / 2, sorted.end());
    const double median = sorted[sorted.size() / 2];
    const bool weak = !(median > 0) || hi < 1.05 * median;
    if ((flat || weak) && !densified_) {
      // The peak may be narrower than the coarse spacing: scan the midpoints once.
      densified_ = true;
      const double span = common_.max_step - common_.min_step;
      const int k = opt_.coarse_points - 1;
      for (int i = 0; i < k; ++i) {
        const int f = clamp_step(common_.min_step + (i + 0.5) * span / k);
        if (!observed(f)) coarse_.push_back(f);
      }
      spacing_ /= 2;
      return;
    }
    if (flat) {
      if (!refuse_if_no_signal()) return;
      finish(AutofocusStatus::failed, -1, 0, NAN,
             "no sharpness peak: over the coarse scan the score varies by only " +
                 std::to_string(lo > 0 ? 100 * (hi / lo - 1) : 0.0) + " %");
      return;
    }
  }
  if (!pending_.empty()) return;
  evaluate();
}

void BracketFitAutofocus::evaluate() {
  if (!fine_) {
    // Coarse scan done and peaked. The Lorentzian fit of all coarse frames is reported as the
    // model; the first triple is centred on the Gaussian interpolation of the coarse maximum
    // and its neighbours, spaced a quarter of the coarse spacing.
    const auto x_of_step = opt_.fit_in_wd ? common_.wd_mm_of_step : std::function<double(double)>{};
    model_ = fit_peak_model(history_, common_.min_step, common_.max_step, opt_.sharpness_rel_noise,
                            x_of_step);
    const double c = coarse_peak_centre(history_, best_sample(), spacing_);
    fine_ = true;
    fine_begin_ = history_.size();
    centre_ = clamp_step(c);
    spacing_h_ = std::max(opt_.min_pair_spacing, static_cast<int>(std::lround(spacing_ / 4)));
    window_ = 2.6 * spacing_h_;
    const int cc = static_cast<int>(centre_);
    for (int f : {cc, cc - spacing_h_, cc + spacing_h_})
      if (f >= common_.min_step && f <= common_.max_step) pending_.push_back(f);
    return;
  }
  // A triple or a pair has been scanned: a new estimate of the centre of symmetry.
  ++pairs_;
  bool sym_ok = false;
  if (pairs_ == 1) {
    // After the first triple (c - d, c, c + d): the vertex of the Gaussian through it (a
    // parabola in log S), at most 1.5 d out when a side is the sharpest.
    const int cc = static_cast<int>(centre_), d = spacing_h_;
    const double sm = fine_sharpness(cc - d), s0 = fine_sharpness(cc), sp = fine_sharpness(cc + d);
    if (std::isfinite(sm) && std::isfinite(s0) && std::isfinite(sp)) {
      const double la = std::log(std::max(sm, 1e-12)), lb = std::log(std::max(s0, 1e-12)),
                   lc = std::log(std::max(sp, 1e-12));
      const double den = la - 2 * lb + lc;
      double off = sp > sm ? 1.0 : -1.0;
      if (den < 0) off = std::clamp(0.5 * (la - lc) / den, -1.5, 1.5);
      centre_ = cc + off * d;
    } else {
      centre_ = history_[best_fine()].focus_step;  // the triple did not fit in the range
    }
  } else {
    // Far from the peak the curve is not one symmetric shape (a narrow peak on a broad base
    // at low magnification): the symmetric fit only once the pairs are close in, a Lorentzian
    // over the refinement frames before.
    std::optional<std::pair<double, double>> sym;
    if (window_ <= opt_.symmetric_window) sym = symmetric_peak(centre_, window_);
    // The pairs may have wandered off to one flank: look wider before giving up.
    if (!sym && 2 * window_ <= opt_.symmetric_window) sym = symmetric_peak(centre_, 2 * window_);
    if (sym) {
      centre_ = sym->first;
      sigma_ = sym->second;
      sym_ok = true;
    } else {
      const std::vector<FocusSample> fine(
          history_.begin() + static_cast<std::ptrdiff_t>(fine_begin_), history_.end());
      const auto x_of = opt_.vertex_in_inverse_wd && common_.wd_mm_of_step
                            ? std::function<double(double)>(
                                  [this](double f) { return 1.0 / common_.wd_mm_of_step(f); })
                            : std::function<double(double)>{};
      const PeakModel m =
          fit_peak_model(fine, common_.min_step, common_.max_step, opt_.sharpness_rel_noise, x_of);
      const int best = history_[best_fine()].focus_step;
      // A fit whose peak lies beyond the frames, or far from the sharpest, is no estimate.
      if (m.ok && std::abs(m.f0 - best) <= spacing_h_)
        centre_ = m.f0;
      else
        centre_ = best;
    }
  }
  centre_ = std::clamp(centre_, double(common_.min_step), double(common_.max_step));
  if (spacing_h_ <= opt_.min_pair_spacing) {
    // Noise-aware stop: when the closest pairs leave the centre uncertain (no symmetric fit,
    // or its sigma above extend_sigma), one more pair around the estimate, within
    // extra_frames beyond the budget.
    const bool settled = sym_ok && sigma_ <= opt_.extend_sigma;
    if (!settled && extra_granted_ + 2 <= opt_.extra_frames) {
      extra_granted_ += 2;
      const int cc = clamp_step(centre_);
      const int h = opt_.min_pair_spacing + 1;
      std::vector<int> pair{cc - h, cc + h};
      if (pairs_ % 2 == 0) std::swap(pair[0], pair[1]);
      for (int f : pair)
        if (f >= common_.min_step && f <= common_.max_step) pending_.push_back(f);
      if (!pending_.empty()) return;
    }
    finish_fine("symmetric pairs down to " + std::to_string(spacing_h_) + " steps" +
                (extra_granted_ > 0 ? " and " + std::to_string(extra_granted_) +
                                          " frames more for an uncertain centre"
                                    : ""));
    return;
  }
  // The next pair, closer in; the fit that follows uses the frames within a few spacings.
  window_ = std::max(2.6 * spacing_h_, 8.0);
  spacing_h_ =
      std::max(opt_.min_pair_spacing, static_cast<int>(std::lround(opt_.pair_shrink * spacing_h_)));
  const int cc = clamp_step(centre_);
  std::vector<int> pair{cc - spacing_h_, cc + spacing_h_};
  // Alternate the order: a slow drift of the score (charging) then tilts successive pairs
  // opposite ways instead of always the same.
  if (pairs_ % 2 == 0) std::swap(pair[0], pair[1]);
  // A step scanned before is scanned again: the pair stays symmetric in time as well as in
  // focus, and a repeat shows the drift.
  for (int f : pair)
    if (f >= common_.min_step && f <= common_.max_step) pending_.push_back(f);
  if (pending_.empty() || static_cast<int>(history_.size() + pending_.size()) > budget()) {
    pending_.clear();
    finish_fine("no room for a closer pair");
  }
}

int BracketFitAutofocus::best_fine() const {
  std::size_t best = fine_begin_ < history_.size() ? fine_begin_ : 0;
  for (std::size_t i = best; i < history_.size(); ++i)
    if (history_[i].sharpness > history_[best].sharpness) best = i;
  return static_cast<int>(best);
}

void BracketFitAutofocus::finish_fine(const std::string& why) {
  if (!fine_ || fine_begin_ >= history_.size()) {
    const int step = model_.ok ? clamp_step(model_.f0) : history_[best_sample()].focus_step;
    finish(AutofocusStatus::converged, step,
           model_.ok ? std::erf(1.0 / (std::sqrt(2.0) * std::max(model_.sigma_f0, 1e-6)))
                     : bracket_confidence(step),
           model_.sigma_f0, why + "; coarse frames only");
    return;
  }
  double f0 = centre_, sigma = sigma_;
  std::string how = "centre of symmetry";
  auto sym = symmetric_peak(centre_, window_);
  if (!sym) sym = symmetric_peak(centre_, 2 * window_);  // the pairs wandered to one flank
  if (sym) {
    f0 = sym->first;
    sigma = sym->second;
  } else if (!std::isfinite(sigma)) {
    f0 = history_[best_fine()].focus_step;
    sigma = std::max(1.0, spacing_h_ / std::sqrt(12.0));
    how = "sharpest frame";
  }
  model_.sigma_f0 = sigma;
  finish(AutofocusStatus::converged, clamp_step(f0),
         std::erf(1.0 / (std::sqrt(2.0) * std::max(sigma, 1e-6))), sigma,
         why + "; " + how + ": F0 = " + std::to_string(f0) + ", sigma " + std::to_string(sigma) +
             " steps");
}

std::optional<std::pair<double, double>> BracketFitAutofocus::symmetric_peak(double guess,
                                                                             double window) const {
  const bool in_wd = opt_.vertex_in_inverse_wd && static_cast<bool>(common_.wd_mm_of_step);
  auto x_of = [&](double f) { return in_wd ? 1.0 / common_.wd_mm_of_step(f) : f; };
  const double g =
      std::clamp(guess, double(common_.min_step) + 0.5, double(common_.max_step) - 0.5);
  const double slope = x_of(g + 0.5) - x_of(g - 0.5);  // x per step at the guess
  if (!(slope != 0) || !std::isfinite(slope)) return std::nullopt;
  struct P {
    double xi, s, t;
  };
  std::vector<P> pts;
  for (std::size_t i = fine_begin_; i < history_.size(); ++i) {
    const auto& h = history_[i];
    if (std::abs(h.focus_step - g) > window || !(h.sharpness > 0)) continue;
    pts.push_back({(x_of(h.focus_step) - x_of(g)) / slope, h.sharpness, static_cast<double>(i)});
  }
  const std::size_t n = pts.size();
  if (n < 5) return std::nullopt;
  std::vector<double> xs;
  for (const auto& p : pts) xs.push_back(p.xi);
  std::sort(xs.begin(), xs.end());
  // The sharpest frame must have frames on both sides: otherwise the peak lies beyond the
  // window and a symmetric shape fitted to one flank only finds a spurious centre.
  const auto sharpest =
      std::max_element(pts.begin(), pts.end(), [](const P& a, const P& b) { return a.s < b.s; });
  if (!(sharpest->xi > xs.front() && sharpest->xi < xs.back())) return std::nullopt;
  const double lo = xs[1], hi = xs[n - 2];  // at least two frames on each side of the centre
  if (!(hi > lo)) return std::nullopt;
  double tm = 0;
  for (const auto& p : pts) tm += p.t;
  tm /= static_cast<double>(n);
  // The drift term needs a step scanned twice (or enough frames) to be told from the shape.
  bool repeat = false;
  for (std::size_t i = 0; i < n && !repeat; ++i)
    for (std::size_t j = i + 1; j < n && !repeat; ++j) repeat = pts[i].xi == pts[j].xi;
  const bool drift = n >= 6 && (repeat || n >= static_cast<std::size_t>(opt_.drift_min_frames));
  const int k = drift ? 4 : 3;
  const double e = std::max(opt_.peak_rounding, 0.05);
  auto rss_at = [&](double x0) {
    Eigen::MatrixXd a(static_cast<Eigen::Index>(n), k);
    Eigen::VectorXd b(static_cast<Eigen::Index>(n));
    for (std::size_t i = 0; i < n; ++i) {
      const auto r = static_cast<Eigen::Index>(i);
      const double u = pts[i].xi - x0, w = 1.0 / pts[i].s;  // relative errors
      a(r, 0) = w;
      a(r, 1) = w * std::sqrt(u * u + e * e);
      a(r, 2) = w * u * u;
      if (drift) a(r, 3) = w * (pts[i].t - tm);
      b[r] = 1.0;  // w * s
    }
    const Eigen::VectorXd c = a.colPivHouseholderQr().solve(b);
    return (a * c - b).squaredNorm();
  };
  const double dx = 0.02;
  std::vector<double> grid, rss;
  for (double x0 = lo; x0 <= hi + 1e-9; x0 += dx) {
    grid.push_back(x0);
    rss.push_back(rss_at(x0));
  }
  const auto it = std::min_element(rss.begin(), rss.end());
  if (it == rss.end() || !std::isfinite(*it)) return std::nullopt;
  const std::size_t ib = static_cast<std::size_t>(it - rss.begin());
  if (ib == 0 || ib + 1 == rss.size()) return std::nullopt;  // no minimum inside: no symmetry found
  const double x0 = grid[ib];
  for (const auto& p : pts)  // the fit on a flank: its centre is contradicted by the frames
    if (p.s * (1 + kCentreContradiction) < sharpest->s &&
        std::abs(p.xi - x0) + kCentrePlaySteps < std::abs(sharpest->xi - x0))
      return std::nullopt;
  // Sigma: where the residual sum rises by one residual variance (never below the score noise).
  const double dof = static_cast<double>(n) - k - 1;
  const double s2 =
      std::max(dof > 0 ? *it / dof : 0.0, opt_.sharpness_rel_noise * opt_.sharpness_rel_noise);
  std::size_t l = ib, r = ib;
  while (l > 0 && rss[l] < *it + s2) --l;
  while (r + 1 < rss.size() && rss[r] < *it + s2) ++r;
  const double sigma = std::max(0.5 * (grid[r] - grid[l]), 0.1);
  // Back to steps by bisection (x(F) is monotonic).
  const double xt = x_of(g) + x0 * slope;
  double fl = common_.min_step, fh = common_.max_step;
  const bool rising = x_of(fh) > x_of(fl);
  for (int iter = 0; iter < 60; ++iter) {
    const double mid = 0.5 * (fl + fh);
    if ((x_of(mid) < xt) == rising)
      fl = mid;
    else
      fh = mid;
  }
  return std::make_pair(0.5 * (fl + fh), sigma);
}

double BracketFitAutofocus::fine_sharpness(int step) const {
  double v = -std::numeric_limits<double>::infinity();
  for (std::size_t i = fine_begin_; i < history_.size(); ++i)
    if (history_[i].focus_step == step) v = std::max(v, history_[i].sharpness);
  return v;
}

}  // namespace semservo::control
