#include "semservo/sim/drift.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <utility>

#include "semservo/sim/random.hpp"

namespace semservo::sim {

DriftConfig DriftConfig::preset(const std::string& name) {
  // DriftConfig's fields in order: vx, vy (nm/s), settle x, y (nm), settle tau (s), walk
  // (nm/sqrt(s)), charging jumps (rate Hz, size nm).
  static const std::pair<const char*, DriftConfig> kPresets[] = {
      {"none", {}},
      // Table 3.8 (10,000x, pixel 21.23 nm): translation changes by about (-1.51, +1.0) px every
      // 30 s, i.e. (-1.07, +0.71) nm/s; tables 3.9-3.10 show ~0.6 nm/s along y at 15-20 kx.
      {"thesis", {-1.069, 0.708, 3.0, -2.0, 120, 0.05, 0.01, 15}},
      {"strong", {-4.0, 2.5, 20, -15, 120, 0.3, 0.03, 40}},
  };
  for (const auto& [n, c] : kPresets)
    if (name == n) return c;
  throw std::invalid_argument("drift preset '" + name + "' is not one of none, thesis, strong");
}

DriftModel::DriftModel(const DriftConfig& cfg, std::uint64_t seed, bool charging_enabled)
    : cfg_(cfg), seed_(mix64(seed, 0xD41F7ull)), charging_(charging_enabled) {
  walk_x_.push_back(0);
  walk_y_.push_back(0);
}

void DriftModel::extend_walk(std::size_t n) const {
  while (walk_x_.size() < n) {
    const std::size_t k = walk_x_.size();
    Rng rng(mix64(seed_, k));
    double dx = cfg_.walk_nm_per_sqrt_s * rng.normal();
    double dy = cfg_.walk_nm_per_sqrt_s * rng.normal();
    if (charging_ && cfg_.charging_jump_rate_hz > 0 && rng.uniform() < cfg_.charging_jump_rate_hz) {
      dx += cfg_.charging_jump_nm * rng.normal();
      dy += cfg_.charging_jump_nm * rng.normal();
    }
    walk_x_.push_back(walk_x_.back() + dx);
    walk_y_.push_back(walk_y_.back() + dy);
  }
}

void DriftModel::displacement_nm(double t_s, double& x, double& y) const {
  if (t_s < 0) t_s = 0;
  const double settle = 1.0 - std::exp(-t_s / cfg_.settle_tau_s);
  x = cfg_.vx_nm_s * t_s + cfg_.settle_x_nm * settle;
  y = cfg_.vy_nm_s * t_s + cfg_.settle_y_nm * settle;
  if (cfg_.walk_nm_per_sqrt_s > 0 || (charging_ && cfg_.charging_jump_rate_hz > 0)) {
    // Cap the cache at ~100 h of simulated time; beyond it the walk stays frozen.
    const double tt = std::min(t_s, 360000.0);
    const auto k = static_cast<std::size_t>(tt);
    extend_walk(k + 2);
    const double f = tt - static_cast<double>(k);
    // Charging jumps are steps, the walk is interpolated: a jump shows as a fast (1 s) slide.
    x += walk_x_[k] + f * (walk_x_[k + 1] - walk_x_[k]);
    y += walk_y_[k] + f * (walk_y_[k + 1] - walk_y_[k]);
  }
  for (const Vibration& v : vibrations_) {
    if (t_s < v.start_s || t_s > v.start_s + v.duration_s) continue;
    const double ph = 2 * M_PI * v.frequency_hz * (t_s - v.start_s);
    x += v.amplitude_nm * std::sin(ph);
    y += 0.6 * v.amplitude_nm * std::sin(1.37 * ph + 0.5);
  }
}

}  // namespace semservo::sim
