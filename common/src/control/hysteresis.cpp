// Hysteresis models: thesis polynomials (eq. 5.9-5.12) and Prandtl-Ishlinskii with inverse.
#include "semservo/control/hysteresis.hpp"

#include <Eigen/Dense>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

namespace semservo::control {

// ---------------------------------------------------------------- polynomials

double BranchPolynomial::voltage_v(double d) const {
  return (((a[0] * d + a[1]) * d + a[2]) * d + a[3]) * d + a[4];
}

AxisPolynomials thesis_polynomials_x() {  // table 5.1
  return {{{-5.3343e-7, 0.00017528, -0.017184, 1.6457, -19.018}},
          {{2.6118e-7, -2.2086e-5, 0.0032187, 0.73526, -21.086}}};
}

AxisPolynomials thesis_polynomials_y() {  // table 5.2
  return {{{-5.6939e-7, 0.00018878, -0.020198, 1.8527, -19.171}},
          {{4.9101e-7, -7.3072e-5, 0.0056593, 0.77264, -22.073}}};
}

std::vector<double> sweep_voltages(double lo, double hi, double step) {
  if (!(step > 0) || !(hi > lo))
    throw std::invalid_argument("sweep_voltages: need lo < hi, step > 0");
  std::vector<double> v;
  const int n = static_cast<int>(std::floor((hi - lo) / step + 1e-9));
  for (int i = 0; i <= n; ++i) v.push_back(lo + i * step);
  for (int i = n - 1; i >= 0; --i) v.push_back(lo + i * step);
  return v;
}

BranchPolynomial fit_branch_polynomial(std::span<const double> d, std::span<const double> v) {
  if (d.size() != v.size()) throw std::invalid_argument("fit_branch_polynomial: size mismatch");
  if (d.size() < 5) throw std::invalid_argument("fit_branch_polynomial: need at least 5 samples");
  double s = 0;
  for (double x : d) s = std::max(s, std::abs(x));
  if (s == 0) s = 1;
  // Fit in t = d / s for conditioning, then scale the coefficients back to um.
  Eigen::MatrixXd a(static_cast<Eigen::Index>(d.size()), 5);
  Eigen::VectorXd b(static_cast<Eigen::Index>(d.size()));
  for (std::size_t k = 0; k < d.size(); ++k) {
    const double t = d[k] / s;
    const auto r = static_cast<Eigen::Index>(k);
    a(r, 4) = 1;
    for (int j = 3; j >= 0; --j) a(r, j) = a(r, j + 1) * t;
    b(r) = v[k];
  }
  Eigen::VectorXd c = a.colPivHouseholderQr().solve(b);
  BranchPolynomial p;
  for (int j = 0; j < 5; ++j) p.a[static_cast<std::size_t>(j)] = c(j) / std::pow(s, 4 - j);
  return p;
}

AxisPolynomials fit_sweep_polynomials(std::span<const double> v, std::span<const double> d) {
  if (v.size() != d.size()) throw std::invalid_argument("fit_sweep_polynomials: size mismatch");
  if (v.size() < 10) throw std::invalid_argument("fit_sweep_polynomials: sweep too short");
  const auto top = static_cast<std::size_t>(std::max_element(v.begin(), v.end()) - v.begin());
  AxisPolynomials out;
  out.ascending = fit_branch_polynomial(d.subspan(0, top + 1), v.subspan(0, top + 1));
  out.descending = fit_branch_polynomial(d.subspan(top), v.subspan(top));
  return out;
}

PolynomialCompensator::PolynomialCompensator(AxisPolynomials poly, double min_v, double max_v)
    : poly_(poly), min_v_(min_v), max_v_(max_v) {}

double PolynomialCompensator::voltage_for_um(double desired_um) {
  if (!first_ && desired_um != last_um_) ascending_ = desired_um > last_um_;
  first_ = false;
  last_um_ = desired_um;
  const auto& branch = ascending_ ? poly_.ascending : poly_.descending;
  return std::clamp(branch.voltage_v(desired_um), min_v_, max_v_);
}

// ---------------------------------------------------------------- Prandtl-Ishlinskii

PrandtlIshlinskii::PrandtlIshlinskii(std::vector<double> r, std::vector<double> p)
    : r_(std::move(r)), p_(std::move(p)) {
  if (r_.empty() || r_.size() != p_.size())
    throw std::invalid_argument("PrandtlIshlinskii: thresholds and weights must match, non-empty");
  if (r_[0] != 0) throw std::invalid_argument("PrandtlIshlinskii: r[0] must be 0");
  for (std::size_t i = 1; i < r_.size(); ++i)
    if (!(r_[i] > r_[i - 1])) throw std::invalid_argument("PrandtlIshlinskii: r must increase");
  for (double r : r_) ops_.push_back({r, 0.0});
}

double PrandtlIshlinskii::apply(double u) {
  double y = 0;
  for (std::size_t i = 0; i < ops_.size(); ++i) y += p_[i] * ops_[i].apply(u);
  return y;
}

double PrandtlIshlinskii::peek(double u) const {
  double y = 0;
  for (std::size_t i = 0; i < ops_.size(); ++i) y += p_[i] * ops_[i].peek(u);
  return y;
}

void PrandtlIshlinskii::reset(double u) {
  for (auto& op : ops_) op.state = u;
}

void PrandtlIshlinskii::reset_from_above(double u) {
  for (auto& op : ops_) op.state = u + op.r;
}

PrandtlIshlinskii PrandtlIshlinskii::inverse() const {
  if (p_.empty() || !(p_[0] > 0))
    throw std::invalid_argument("PrandtlIshlinskii::inverse: needs p0 > 0");
  for (double p : p_)
    if (p < 0) throw std::invalid_argument("PrandtlIshlinskii::inverse: needs p_i >= 0");
  const std::size_t n = p_.size();
  std::vector<double> r(n), p(n);
  double cum = 0;  // sum_{j<i} p_j
  for (std::size_t i = 0; i < n; ++i) {
    double ri = 0;
    for (std::size_t j = 0; j <= i; ++j) ri += p_[j] * (r_[i] - r_[j]);
    r[i] = ri;
    const double cum_i = cum + p_[i];
    p[i] = i == 0 ? 1.0 / p_[0] : -p_[i] / (cum_i * cum);
    cum = cum_i;
  }
  // Zero-weight operators give coinciding thresholds; nudge so r stays strictly increasing.
  for (std::size_t i = 1; i < n; ++i)
    if (!(r[i] > r[i - 1])) r[i] = r[i - 1] + 1e-12 * (1.0 + std::abs(r[i - 1]));
  PrandtlIshlinskii inv(std::move(r), std::move(p));
  return inv;
}

// ---------------------------------------------------------------- identification

std::vector<double> nnls(const std::vector<std::vector<double>>& rows, std::span<const double> b,
                         const std::vector<bool>& constrained) {
  const auto m = static_cast<Eigen::Index>(rows.size());
  const auto n = static_cast<Eigen::Index>(constrained.size());
  if (m == 0 || static_cast<std::size_t>(m) != b.size())
    throw std::invalid_argument("nnls: rows and b must match and be non-empty");
  Eigen::MatrixXd a(m, n);
  for (Eigen::Index i = 0; i < m; ++i) {
    if (static_cast<Eigen::Index>(rows[static_cast<std::size_t>(i)].size()) != n)
      throw std::invalid_argument("nnls: ragged rows");
    for (Eigen::Index j = 0; j < n; ++j)
      a(i, j) = rows[static_cast<std::size_t>(i)][static_cast<std::size_t>(j)];
  }
  Eigen::VectorXd bb = Eigen::Map<const Eigen::VectorXd>(b.data(), m);
  // Unit-norm columns for conditioning; positive scaling keeps the sign constraints.
  Eigen::VectorXd scale(n);
  for (Eigen::Index j = 0; j < n; ++j) {
    const double s = a.col(j).norm();
    scale(j) = s > 0 ? s : 1.0;
    a.col(j) /= scale(j);
  }
  std::vector<bool> passive(static_cast<std::size_t>(n));
  for (Eigen::Index j = 0; j < n; ++j)
    passive[static_cast<std::size_t>(j)] = !constrained[static_cast<std::size_t>(j)];
  auto solve_passive = [&](Eigen::VectorXd& z) {
    std::vector<Eigen::Index> idx;
    for (Eigen::Index j = 0; j < n; ++j)
      if (passive[static_cast<std::size_t>(j)]) idx.push_back(j);
    z = Eigen::VectorXd::Zero(n);
    if (idx.empty()) return;
    Eigen::MatrixXd ap(m, static_cast<Eigen::Index>(idx.size()));
    for (std::size_t k = 0; k < idx.size(); ++k)
      ap.col(static_cast<Eigen::Index>(k)) = a.col(idx[k]);
    Eigen::VectorXd zp = ap.colPivHouseholderQr().solve(bb);
    for (std::size_t k = 0; k < idx.size(); ++k) z(idx[k]) = zp(static_cast<Eigen::Index>(k));
  };
  Eigen::VectorXd x;
  solve_passive(x);
  const double tol = 1e-10 * (1.0 + bb.norm());
  for (int outer = 0; outer < 3 * n + 10; ++outer) {
    Eigen::VectorXd w = a.transpose() * (bb - a * x);
    Eigen::Index best = -1;
    double best_w = tol;
    for (Eigen::Index j = 0; j < n; ++j)
      if (constrained[static_cast<std::size_t>(j)] && !passive[static_cast<std::size_t>(j)] &&
          w(j) > best_w) {
        best_w = w(j);
        best = j;
      }
    if (best < 0) break;
    passive[static_cast<std::size_t>(best)] = true;
    for (int inner = 0; inner < 3 * n + 10; ++inner) {
      Eigen::VectorXd z;
      solve_passive(z);
      bool feasible = true;
      double alpha = std::numeric_limits<double>::infinity();
      for (Eigen::Index j = 0; j < n; ++j)
        if (constrained[static_cast<std::size_t>(j)] && passive[static_cast<std::size_t>(j)] &&
            z(j) <= 0) {
          feasible = false;
          const double denom = x(j) - z(j);
          if (denom > 0) alpha = std::min(alpha, x(j) / denom);
        }
      if (feasible) {
        x = z;
        break;
      }
      if (!std::isfinite(alpha)) alpha = 0;
      x += alpha * (z - x);
      for (Eigen::Index j = 0; j < n; ++j)
        if (constrained[static_cast<std::size_t>(j)] && passive[static_cast<std::size_t>(j)] &&
            x(j) <= 1e-14) {
          passive[static_cast<std::size_t>(j)] = false;
          x(j) = 0;
        }
    }
  }
  std::vector<double> out(static_cast<std::size_t>(n));
  for (Eigen::Index j = 0; j < n; ++j) out[static_cast<std::size_t>(j)] = x(j) / scale(j);
  return out;
}

namespace {

/// Fits the linear part (weights, bias, c2, c3) for a fixed output curvature k; returns the
/// model and its RMS residual in y.
std::pair<HysteresisModel, double> fit_for_k(const std::vector<std::vector<double>>& rows,
                                             std::span<const double> y, double k,
                                             HysteresisModel base, int n_ops,
                                             const PiIdentificationOptions& opt) {
  std::vector<double> z(y.size());
  for (std::size_t i = 0; i < y.size(); ++i) {
    // Invert y = z + k z^2 on the branch through the origin.
    z[i] = std::abs(k) < 1e-15
               ? y[i]
               : (-1.0 + std::sqrt(std::max(0.0, 1.0 + 4.0 * k * y[i]))) / (2.0 * k);
  }
  const int n_params = static_cast<int>(rows.front().size());
  std::vector<bool> constrained(static_cast<std::size_t>(n_params), false);
  for (int i = 0; i < n_ops; ++i) constrained[static_cast<std::size_t>(i)] = true;
  auto x = nnls(rows, z, constrained);
  std::vector<double> p(x.begin(), x.begin() + n_ops);
  if (!(p[0] > 0)) p[0] = 1e-9;  // keep the model invertible
  base.pi = PrandtlIshlinskii(base.pi.thresholds(), p);
  base.bias_um = x[static_cast<std::size_t>(n_ops)];
  base.c2 = opt.polynomial_terms ? x[static_cast<std::size_t>(n_ops + 1)] : 0.0;
  base.c3 = opt.polynomial_terms ? x[static_cast<std::size_t>(n_ops + 2)] : 0.0;
  base.k_per_um = k;
  double ss = 0;
  for (std::size_t i = 0; i < rows.size(); ++i) {
    double zi = 0;
    for (int j = 0; j < n_params; ++j)
      zi += rows[i][static_cast<std::size_t>(j)] * x[static_cast<std::size_t>(j)];
    const double e = base.output_um(zi) - y[i];
    ss += e * e;
  }
  return {base, std::sqrt(ss / static_cast<double>(rows.size()))};
}

}  // namespace

HysteresisModel identify_prandtl_ishlinskii(std::span<const double> u, std::span<const double> y,
                                            const PiIdentificationOptions& opt) {
  if (u.size() != y.size())
    throw std::invalid_argument("identify_prandtl_ishlinskii: size mismatch");
  const int n_ops = std::max(1, opt.operators);
  const int n_params = n_ops + 1 + (opt.polynomial_terms ? 2 : 0);
  if (static_cast<int>(u.size()) < 2 * n_params)
    throw std::invalid_argument("identify_prandtl_ishlinskii: need at least " +
                                std::to_string(2 * n_params) + " samples, got " +
                                std::to_string(u.size()));
  for (std::size_t i = 0; i < u.size(); ++i)
    if (!std::isfinite(u[i]) || !std::isfinite(y[i]))
      throw std::invalid_argument("identify_prandtl_ishlinskii: sample " + std::to_string(i) +
                                  " is not finite");
  HysteresisModel m;
  m.u0_v = u[0];
  const auto [lo, hi] = std::minmax_element(u.begin(), u.end());
  const double range = *hi - *lo;
  if (!(range > 0)) throw std::invalid_argument("identify_prandtl_ishlinskii: input does not vary");
  m.u_min_v = *lo;
  m.u_max_v = *hi;
  m.start_from_above = opt.start_from_above;
  const double h = opt.threshold_span * range / 2.0;
  std::vector<PlayOperator> ops(static_cast<std::size_t>(n_ops));
  std::vector<double> r(static_cast<std::size_t>(n_ops));
  for (int i = 0; i < n_ops; ++i) {
    r[static_cast<std::size_t>(i)] = h * i / n_ops;
    const double ri = r[static_cast<std::size_t>(i)];
    ops[static_cast<std::size_t>(i)] = {ri, opt.start_from_above ? ri : 0.0};
  }
  m.pi = PrandtlIshlinskii(r, std::vector<double>(r.size(), 1.0));
  std::vector<std::vector<double>> rows;
  rows.reserve(u.size());
  for (double uk : u) {
    const double ut = uk - m.u0_v;
    std::vector<double> row;
    for (auto& op : ops) row.push_back(op.apply(ut));
    row.push_back(1.0);
    if (opt.polynomial_terms) {
      row.push_back(ut * ut);
      row.push_back(ut * ut * ut);
    }
    rows.push_back(std::move(row));
  }
  auto best = fit_for_k(rows, y, 0.0, m, n_ops, opt);
  if (opt.output_map) {
    // Golden-section search on k; |k| * y_range <= 0.5 covers strongly bent branches.
    const auto [ylo, yhi] = std::minmax_element(y.begin(), y.end());
    const double y_abs = std::max(std::abs(*ylo), std::abs(*yhi));
    const double k_max = 0.5 / std::max(y_abs, 1e-9);
    double a = -k_max * 0.49, b = k_max;  // keep 1 + 4 k y > 0
    const double g = (std::sqrt(5.0) - 1.0) / 2.0;
    double c = b - g * (b - a), d = a + g * (b - a);
    auto fc = fit_for_k(rows, y, c, m, n_ops, opt), fd = fit_for_k(rows, y, d, m, n_ops, opt);
    for (int it = 0; it < 40; ++it) {
      if (fc.second < fd.second) {
        b = d;
        d = c;
        fd = fc;
        c = b - g * (b - a);
        fc = fit_for_k(rows, y, c, m, n_ops, opt);
      } else {
        a = c;
        c = d;
        fc = fd;
        d = a + g * (b - a);
        fd = fit_for_k(rows, y, d, m, n_ops, opt);
      }
    }
    for (auto* cand : {&fc, &fd})
      if (cand->second < best.second) best = *cand;
  }
  return best.first;
}

std::vector<double> simulate(const HysteresisModel& model, std::span<const double> u) {
  PrandtlIshlinskii pi = model.pi;
  if (model.start_from_above)
    pi.reset_from_above(0.0);
  else
    pi.reset(0.0);
  std::vector<double> y;
  y.reserve(u.size());
  for (double uk : u) {
    const double ut = uk - model.u0_v;
    y.push_back(model.output_um(model.bias_um + pi.apply(ut) + model.c2 * ut * ut +
                                model.c3 * ut * ut * ut));
  }
  return y;
}

PiCompensator::PiCompensator(HysteresisModel model) : model_(std::move(model)) {
  reset(model_.u0_v, model_.start_from_above);
}

void PiCompensator::reset(double u_v, bool from_above) {
  if (from_above)
    model_.pi.reset_from_above(u_v - model_.u0_v);
  else
    model_.pi.reset(u_v - model_.u0_v);
  last_v_ = u_v;
  predicted_um_ = output_for(u_v, false);
}

double PiCompensator::output_for(double u_v, bool commit) {
  const double ut = u_v - model_.u0_v;
  const double pi = commit ? model_.pi.apply(ut) : model_.pi.peek(ut);
  return model_.output_um(model_.bias_um + pi + model_.c2 * ut * ut + model_.c3 * ut * ut * ut);
}

double PiCompensator::peek_um(double u_v) const {
  const double ut = u_v - model_.u0_v;
  return model_.output_um(model_.bias_um + model_.pi.peek(ut) + model_.c2 * ut * ut +
                          model_.c3 * ut * ut * ut);
}

void PiCompensator::observe_voltage(double u_v) {
  predicted_um_ = output_for(u_v, true);
  last_v_ = u_v;
}

void PiCompensator::rezero(double measured_um) {
  if (!std::isfinite(measured_um))
    throw std::invalid_argument("PiCompensator::rezero: measurement is not finite");
  const double ut = last_v_ - model_.u0_v;
  const double z =
      model_.bias_um + model_.pi.peek(ut) + model_.c2 * ut * ut + model_.c3 * ut * ut * ut;
  // Inner value whose output is the measurement: z' + k z'^2 = m.
  const double k = model_.k_per_um;
  double zm = measured_um;
  if (std::abs(k) > 1e-15) {
    const double disc = 1.0 + 4.0 * k * measured_um;
    if (disc < 0)
      throw std::invalid_argument(
          "PiCompensator::rezero: measurement outside the model's output range");
    zm = (std::sqrt(disc) - 1.0) / (2.0 * k);
  }
  model_.bias_um += zm - z;
  predicted_um_ = output_for(last_v_, false);
}

double PiCompensator::voltage_for_um(double desired_um) {
  double lo = model_.u_min_v, hi = model_.u_max_v;
  double u = 0;
  if (output_for(lo, false) >= desired_um) {
    u = lo;
  } else if (output_for(hi, false) <= desired_um) {
    u = hi;
  } else {
    for (int i = 0; i < 60; ++i) {
      const double mid = 0.5 * (lo + hi);
      (output_for(mid, false) < desired_um ? lo : hi) = mid;
    }
    u = 0.5 * (lo + hi);
  }
  observe_voltage(u);
  return u;
}

double max_error_fraction(std::span<const double> a, std::span<const double> b,
                          std::span<const double> ref) {
  if (a.size() != b.size() || ref.empty()) throw std::invalid_argument("max_error_fraction: sizes");
  const auto [lo, hi] = std::minmax_element(ref.begin(), ref.end());
  double e = 0;
  for (std::size_t i = 0; i < a.size(); ++i) e = std::max(e, std::abs(a[i] - b[i]));
  return e / std::max(*hi - *lo, 1e-300);
}

double loop_width_fraction(std::span<const double> u, std::span<const double> y) {
  if (u.size() != y.size() || u.size() < 3)
    throw std::invalid_argument("loop_width_fraction: sizes");
  const auto top = static_cast<std::size_t>(std::max_element(u.begin(), u.end()) - u.begin());
  const auto [lo, hi] = std::minmax_element(y.begin(), y.end());
  double gap = 0;
  for (std::size_t i = 0; i <= top; ++i) {
    // Descending branch value at the same input, by linear interpolation.
    for (std::size_t k = top; k + 1 < u.size(); ++k) {
      const double ua = u[k], ub = u[k + 1];
      if ((ua - u[i]) * (ub - u[i]) <= 0 && ua != ub) {
        const double t = (u[i] - ua) / (ub - ua);
        gap = std::max(gap, std::abs(y[k] + t * (y[k + 1] - y[k]) - y[i]));
        break;
      }
    }
  }
  return gap / std::max(*hi - *lo, 1e-300);
}

}  // namespace semservo::control
