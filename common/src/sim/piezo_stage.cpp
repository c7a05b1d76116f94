#include "semservo/sim/piezo_stage.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace semservo::sim {

PrandtlIshlinskii::PrandtlIshlinskii(double u_min, double u_max, double travel_um,
                                     double loop_width_fraction, double skew, int n)
    : u_min_(u_min), u_max_(u_max), travel_um_(travel_um), skew_(skew) {
  if (!(u_max > u_min) || n < 1 || !(loop_width_fraction > 0 && loop_width_fraction < 0.5))
    throw std::invalid_argument("PrandtlIshlinskii: bad range, operator count or loop width");
  const double span = u_max - u_min;
  r_.resize(n);
  p_.resize(n);
  // Thresholds up to half the span; weights fall off so small reversals give narrow loops.
  for (int i = 0; i < n; ++i) {
    r_[i] = span * 0.5 * i / n;
    p_[i] = std::exp(-2.0 * i / n);
  }
  // Bisection on the linear share p0 to hit the requested loop width.
  double lo = 0.0, hi = 50.0;
  for (int it = 0; it < 60; ++it) {
    p0_ = 0.5 * (lo + hi);
    scale_ = 1, offset_ = 0;
    const double w = measure_loop_width(*this);
    if (w > loop_width_fraction)
      lo = p0_;
    else
      hi = p0_;
  }
  // Scale so that a full sweep from the lower branch spans travel_um, starting at 0.
  state_.assign(n, 0.0);
  reset(u_min_);
  const double y0 = raw(u_min_, state_);
  std::vector<double> s = state_;
  for (int k = 0; k <= 200; ++k) {
    const double u = u_min_ + span * k / 200.0;
    for (int i = 0; i < n; ++i) s[i] = std::max(u - r_[i], std::min(u + r_[i], s[i]));
  }
  const double y1 = raw(u_max_, s);
  scale_ = travel_um_ / (y1 - y0);
  offset_ = -y0 * scale_;
}

double PrandtlIshlinskii::raw(double u, const std::vector<double>& st) const {
  const double span = u_max_ - u_min_;
  double y = p0_ * (u - u_min_);
  double norm = p0_ * span;
  for (std::size_t i = 0; i < r_.size(); ++i) {
    y += p_[i] * (st[i] - u_min_);
    norm += p_[i] * span;
  }
  // Quadratic output map on the normalised output: monotonic for |skew| < 1.
  const double x = y / norm;
  return norm * (x + skew_ * x * (x - 1.0));
}

double PrandtlIshlinskii::apply(double u) {
  for (std::size_t i = 0; i < r_.size(); ++i)
    state_[i] = std::max(u - r_[i], std::min(u + r_[i], state_[i]));
  return raw(u, state_) * scale_ + offset_;
}

double PrandtlIshlinskii::peek(double u) const {
  std::vector<double> s = state_;
  for (std::size_t i = 0; i < r_.size(); ++i) s[i] = std::max(u - r_[i], std::min(u + r_[i], s[i]));
  return raw(u, s) * scale_ + offset_;
}

void PrandtlIshlinskii::reset(double u) {
  state_.resize(r_.size());
  for (std::size_t i = 0; i < r_.size(); ++i) state_[i] = u + r_[i];
  // Clamp into the valid band: coming down from above leaves each play at u + r.
  for (std::size_t i = 0; i < r_.size(); ++i)
    state_[i] = std::max(u - r_[i], std::min(u + r_[i], state_[i]));
}

double PrandtlIshlinskii::measure_loop_width(PrandtlIshlinskii m, int samples) {
  m.reset(m.u_min_);
  const double span = m.u_max_ - m.u_min_;
  std::vector<double> up(samples), down(samples);
  for (int k = 0; k < samples; ++k) up[k] = m.apply(m.u_min_ + span * k / (samples - 1));
  for (int k = samples - 1; k >= 0; --k) down[k] = m.apply(m.u_min_ + span * k / (samples - 1));
  const auto [mn, mx] = std::minmax_element(up.begin(), up.end());
  double gap = 0;
  for (int k = 0; k < samples; ++k) gap = std::max(gap, down[k] - up[k]);
  return gap / (*mx - *mn);
}

PiezoAxis::PiezoAxis(PrandtlIshlinskii model, double creep_gamma, double settle_ms, double u0)
    : model_(std::move(model)), gamma_(creep_gamma), settle_ns_(settle_ms * 1e6), voltage_(u0) {
  model_.reset(u0);
  base_um_ = model_.apply(u0);
}

void PiezoAxis::command(double volts, std::int64_t t_ns) {
  const double y_prev = model_.peek(voltage_);
  const double y_new = model_.apply(volts);
  voltage_ = volts;
  if (y_new != y_prev) steps_.push_back({t_ns, y_new - y_prev});
  // Fold old steps into the base with their creep frozen at its present value, bounding memory.
  while (steps_.size() > 512) {
    const Step s = steps_.front();
    steps_.pop_front();
    const double dt_s = std::max(0.0, (t_ns - s.t_ns) * 1e-9);
    base_um_ += s.dy_um * (1.0 + gamma_ * std::log10(1.0 + dt_s / 0.1));
  }
}

double PiezoAxis::displacement_um(std::int64_t t_ns) const {
  double y = base_um_;
  for (const Step& s : steps_) {
    const double dt_ns = static_cast<double>(t_ns - s.t_ns);
    if (dt_ns <= 0) continue;
    const double settle = settle_ns_ > 0 ? 1.0 - std::exp(-dt_ns / settle_ns_) : 1.0;
    y += s.dy_um * settle * (1.0 + gamma_ * std::log10(1.0 + dt_ns * 1e-9 / 0.1));
  }
  return y;
}

PiezoStage::PiezoStage(const PiezoStageConfig& c) {
  for (int a = 0; a < 3; ++a)
    axes_.emplace_back(
        PrandtlIshlinskii(c.u_min_v, c.u_max_v, c.travel_um, c.loop_width[a], c.skew[a]),
        c.creep_gamma, c.settle_ms, c.initial_v);
}

}  // namespace semservo::sim
