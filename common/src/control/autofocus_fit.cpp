// Our autofocus: a coarse bracket, then a Lorentzian-plus-floor peak model refitted as frames
// arrive. Why a Lorentzian: for a texture with correlation length l blurred by a Gaussian of
// sigma = c |F - F0|, the image variance falls as l^2 / (l^2 + 2 sigma^2), i.e. a Lorentzian in
// the focus step on top of the noise variance; normalised variance divides both by the mean.
#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

#include <Eigen/Dense>

#include "semservo/control/autofocus.hpp"

namespace semservo::control {

namespace {

struct Lin2 {
  double b = 0, a = 0, cost = std::numeric_limits<double>::infinity();
};

/// For fixed (f0, w), the best floor b >= 0 and amplitude a > 0 in relative least squares.
Lin2 solve_linear(const std::vector<FocusSample>& s, double f0, double w) {
  double s11 = 0, s12 = 0, s22 = 0, t1 = 0, t2 = 0;
  for (const auto& x : s) {
    const double v = 1.0 / std::max(std::abs(x.sharpness), 1e-12);
    const double u = (x.focus_step - f0) / w;
    const double g = 1.0 / (1.0 + u * u);
    const double v2 = v * v;
    s11 += v2;
    s12 += v2 * g;
    s22 += v2 * g * g;
    t1 += v2 * x.sharpness;
    t2 += v2 * g * x.sharpness;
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
  for (const auto& x : s) {
    const double u = (x.focus_step - f0) / w;
    const double e = (x.sharpness - r.b - r.a / (1 + u * u)) / std::max(std::abs(x.sharpness), 1e-12);
    cost += e * e;
  }
  r.cost = cost;
  return r;
}

}  // namespace

double BracketFitAutofocus::PeakModel::operator()(double f) const {
  const double u = (f - f0) / w;
  return b + a / (1 + u * u);
}

BracketFitAutofocus::PeakModel BracketFitAutofocus::fit_peak_model(
    const std::vector<FocusSample>& samples, int min_step, int max_step, double rel_noise_floor) {
  PeakModel m;
  if (samples.size() < 3) return m;
  const double range = std::max(1, max_step - min_step);
  // Variable projection over (F0, w) on a grid, then Gauss-Newton on all four parameters.
  double best_cost = std::numeric_limits<double>::infinity();
  double best_f0 = 0, best_w = 1;
  const int n_w = 28;
  for (int iw = 0; iw < n_w; ++iw) {
    const double w = 0.7 * std::pow(3.0 * range / 0.7, iw / (n_w - 1.0));
    for (int f0 = min_step; f0 <= max_step; ++f0) {
      const Lin2 r = solve_linear(samples, f0, w);
      if (r.cost < best_cost) {
        best_cost = r.cost;
        best_f0 = f0;
        best_w = w;
      }
    }
  }
  if (!std::isfinite(best_cost)) return m;
  Lin2 lin = solve_linear(samples, best_f0, best_w);
  Eigen::Vector4d p(lin.b, lin.a, best_f0, std::log(best_w));
  const auto n = static_cast<Eigen::Index>(samples.size());
  auto residuals = [&](const Eigen::Vector4d& q, Eigen::VectorXd& r, Eigen::MatrixXd* jac) {
    r.resize(n);
    if (jac) jac->resize(n, 4);
    const double w = std::exp(q[3]);
    for (Eigen::Index i = 0; i < n; ++i) {
      const auto& x = samples[static_cast<std::size_t>(i)];
      const double v = 1.0 / std::max(std::abs(x.sharpness), 1e-12);
      const double u = (x.focus_step - q[2]) / w;
      const double g = 1.0 / (1 + u * u);
      r[i] = (x.sharpness - q[0] - q[1] * g) * v;
      if (jac) {
        // d model / d(b, a, f0, log w), negated and weighted
        const double dg_du = -2 * u * g * g;
        (*jac)(i, 0) = -v;
        (*jac)(i, 1) = -g * v;
        (*jac)(i, 2) = -q[1] * dg_du * (-1.0 / w) * v;
        (*jac)(i, 3) = -q[1] * dg_du * (-u) * v;
      }
    }
  };
  Eigen::VectorXd r;
  Eigen::MatrixXd jac;
  residuals(p, r, &jac);
  double cost = r.squaredNorm();
  double mu = 1e-3;
  for (int it = 0; it < 50; ++it) {
    Eigen::Matrix4d h = jac.transpose() * jac;
    const Eigen::Vector4d g = jac.transpose() * r;
    Eigen::Matrix4d hd = h;
    for (int k = 0; k < 4; ++k) hd(k, k) += mu * std::max(h(k, k), 1e-12);
    const Eigen::Vector4d step = hd.ldlt().solve(-g);
    Eigen::Vector4d q = p + step;
    q[0] = std::max(q[0], 0.0);
    q[1] = std::max(q[1], 1e-12);
    q[2] = std::clamp(q[2], static_cast<double>(min_step), static_cast<double>(max_step));
    q[3] = std::clamp(q[3], std::log(0.3), std::log(5.0 * range));
    Eigen::VectorXd rq;
    residuals(q, rq, nullptr);
    const double cq = rq.squaredNorm();
    if (cq < cost) {
      p = q;
      cost = cq;
      residuals(p, r, &jac);
      mu = std::max(mu / 3, 1e-9);
      if (step.norm() < 1e-6) break;
    } else {
      mu *= 4;
      if (mu > 1e8) break;
    }
  }
  m.b = p[0];
  m.a = p[1];
  m.f0 = p[2];
  m.w = std::exp(p[3]);
  m.rel_rms = std::sqrt(cost / static_cast<double>(n));
  // Covariance: residual scale from the fit when it has spare degrees of freedom, never below
  // the measurement noise floor.
  const double dof = static_cast<double>(n) - 4;
  const double s2 = std::max(dof > 0 ? cost / dof : 0.0, rel_noise_floor * rel_noise_floor);
  const Eigen::Matrix4d h = jac.transpose() * jac;
  Eigen::FullPivLU<Eigen::Matrix4d> lu(h);
  if (lu.rank() == 4) {
    const Eigen::Matrix4d cov = s2 * lu.inverse();
    m.sigma_f0 = cov(2, 2) > 0 ? std::sqrt(cov(2, 2)) : std::numeric_limits<double>::infinity();
  }
  m.ok = true;
  return m;
}

BracketFitAutofocus::BracketFitAutofocus(AutofocusCommonOptions common, BracketFitOptions options)
    : AutofocusLaw(std::move(common)), opt_(options) {
  if (opt_.coarse_points < 3) throw std::invalid_argument("bracket-fit autofocus: coarse_points must be >= 3");
  if (opt_.max_frames < opt_.coarse_points + 1)
    throw std::invalid_argument("bracket-fit autofocus: max_frames must exceed coarse_points");
  if (!(opt_.tolerance_sigma > 0)) throw std::invalid_argument("bracket-fit autofocus: tolerance must be > 0");
  const double span = common_.max_step - common_.min_step;
  // The ends are included so that a peak near either end is seen from both sides.
  for (int i = 0; i < opt_.coarse_points; ++i)
    coarse_.push_back(clamp_step(common_.min_step + i * span / (opt_.coarse_points - 1)));
  spacing_ = span / (opt_.coarse_points - 1);
}

bool BracketFitAutofocus::observed(int step) const {
  return std::any_of(history_.begin(), history_.end(), [&](const FocusSample& s) { return s.focus_step == step; });
}

FocusProposal BracketFitAutofocus::propose() {
  const std::size_t n = history_.size();
  if (n < coarse_.size()) return {AutofocusStatus::running, coarse_[n], mode()};
  const int budget = opt_.max_frames + (densified_ ? opt_.coarse_points + 1 : 0);
  if (static_cast<int>(n) >= budget || pending_.empty()) {
    const int step = model_.ok ? clamp_step(model_.f0) : history_[best_sample()].focus_step;
    const double sigma = model_.ok ? model_.sigma_f0 : NAN;
    const double conf = model_.ok ? std::erf(1.0 / (std::sqrt(2.0) * std::max(sigma, 1e-6)))
                                  : bracket_confidence(step);
    finish(AutofocusStatus::converged, step, conf, sigma,
           "frame budget of " + std::to_string(budget) + " spent; sigma(F0) = " +
               std::to_string(sigma) + " steps");
    return {result_.status, result_.focus_step, mode()};
  }
  const int step = pending_.front();
  pending_.erase(pending_.begin());
  return {AutofocusStatus::running, step, mode()};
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
    if (flat && !densified_) {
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
  model_ = fit_peak_model(history_, common_.min_step, common_.max_step, opt_.sharpness_rel_noise);
  if (model_.ok) {
    // Refit on the frames near the peak only, so that far tails (whose shape the model gets
    // only roughly) do not pull the peak position.
    std::vector<FocusSample> near;
    int below = 0, above = 0;
    for (const auto& h : history_)
      if (std::abs(h.focus_step - model_.f0) <= std::max(3 * model_.w, 3.0)) {
        near.push_back(h);
        below += h.focus_step < model_.f0;
        above += h.focus_step > model_.f0;
      }
    if (near.size() >= 5 && below >= 2 && above >= 2) {
      const PeakModel local = fit_peak_model(near, common_.min_step, common_.max_step, opt_.sharpness_rel_noise);
      if (local.ok) model_ = local;
    }
  }
  if (!model_.ok) {
    // No usable fit: fall back to probing beside the sharpest frame.
    const int b = history_[best_sample()].focus_step;
    pending_.clear();
    for (int d : {-1, +1})
      if (!observed(clamp_step(b + d))) pending_.push_back(clamp_step(b + d));
    return;
  }
  const bool settled = std::isfinite(last_f0_) && std::abs(model_.f0 - last_f0_) < 0.5;
  if (refinements_ > 0 && model_.sigma_f0 < opt_.tolerance_sigma && settled && pending_.empty()) {
    const int step = clamp_step(model_.f0);
    finish(AutofocusStatus::converged, step,
           std::erf(1.0 / (std::sqrt(2.0) * std::max(model_.sigma_f0, 1e-6))), model_.sigma_f0,
           "peak model converged: F0 = " + std::to_string(model_.f0) + ", sigma " +
               std::to_string(model_.sigma_f0) + " steps, width " + std::to_string(model_.w));
    return;
  }
  if (!pending_.empty()) return;
  // Next probes: the predicted peak and symmetric points at about half the fitted width,
  // so the final frames straddle the peak where the curvature is well measured.
  last_f0_ = model_.f0;
  ++refinements_;
  const int c = clamp_step(model_.f0);
  const double span = common_.max_step - common_.min_step;
  // The first probes straddle the coarse maximum by a quarter of the coarse spacing at least:
  // with a single coarse frame on the peak its width is not yet identifiable.
  const double d_min = refinements_ == 1 ? spacing_ / 4 : 1.0;
  int d = static_cast<int>(std::lround(std::clamp(std::max(0.5 * model_.w, d_min), 1.0, span / 8)));
  for (int attempt = 0; attempt < 4 && pending_.empty(); ++attempt) {
    for (int step : {c, c - d, c + d}) {
      const int s = clamp_step(step);
      if (!observed(s) && std::find(pending_.begin(), pending_.end(), s) == pending_.end())
        pending_.push_back(s);
    }
    d = std::max(1, d / 2);
  }
  if (pending_.empty())  // every nearby step already scanned: the estimate cannot improve
    finish(AutofocusStatus::converged, c,
           std::erf(1.0 / (std::sqrt(2.0) * std::max(model_.sigma_f0, 1e-6))), model_.sigma_f0,
           "all steps around the fitted peak already scanned");
}

}  // namespace semservo::control
