#pragma once
/// Global image drift: linear thermal drift + exponential settling + random walk + charging
/// jumps + (fault-plan) vibration, as a displacement of the scene in nm in the scan frame.
#include <cstdint>
#include <string>
#include <vector>

namespace semservo::sim {

/// Drift parameters (nm, s). Presets: "none", "thesis" (tables 3.8-3.10), "strong".
struct DriftConfig {
  double vx_nm_s = 0, vy_nm_s = 0;          ///< linear thermal drift
  double settle_x_nm = 0, settle_y_nm = 0;  ///< amplitude of a (1 - exp(-t/tau)) settling term
  double settle_tau_s = 300;
  double walk_nm_per_sqrt_s = 0;     ///< random-walk diffusion (std of 1 s increments)
  double charging_jump_rate_hz = 0;  ///< mean rate of charging jumps (insulating specimens)
  double charging_jump_nm = 0;       ///< std of a jump's size per axis
  static DriftConfig preset(const std::string& name);  ///< throws std::invalid_argument
};

/// Sinusoidal vibration burst (fault plan).
struct Vibration {
  double start_s = 0, duration_s = 0, amplitude_nm = 0, frequency_hz = 50;
};

/// Deterministic drift for a seed: the same query time always returns the same displacement.
/// Thread safety: none (the World serialises access; the random-walk cache grows lazily).
class DriftModel {
 public:
  DriftModel(const DriftConfig& cfg, std::uint64_t seed, bool charging_enabled);
  /// Displacement of the scene (nm) at world time t_s, x and y in the scan frame at 0 rotation.
  void displacement_nm(double t_s, double& x_nm, double& y_nm) const;
  void add_vibration(const Vibration& v) { vibrations_.push_back(v); }
  const DriftConfig& config() const { return cfg_; }

 private:
  void extend_walk(std::size_t n) const;
  DriftConfig cfg_;
  std::uint64_t seed_;
  bool charging_;
  mutable std::vector<double> walk_x_, walk_y_;  ///< cumulative walk + jumps at integer seconds
  std::vector<Vibration> vibrations_;
};

}  // namespace semservo::sim
