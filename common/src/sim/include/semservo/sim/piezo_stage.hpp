#pragma once
/// Simulated TRITOR-100-like piezo stage: voltage -> displacement through a Prandtl-Ishlinskii
/// hysteresis model, logarithmic creep and a short settling time, per axis.
#include <array>
#include <cstdint>
#include <deque>
#include <vector>

namespace semservo::sim {

/// Classical Prandtl-Ishlinskii operator y = p0*u + sum_i p_i * F_{r_i}[u] with play operators
/// F_r[u](k) = max(u(k) - r, min(u(k) + r, F_r[u](k-1))), followed by a mild quadratic output
/// map so that the ascending and descending branches differ in shape (as in thesis fig. 5.7).
/// Thread safety: none (owned by PiezoStage under the World's mutex).
class PrandtlIshlinskii {
 public:
  /// Builds a model over input range [u_min, u_max] (V) with `n` play operators whose full-range
  /// loop width is `loop_width_fraction` of the displacement range and whose full-range
  /// displacement is `travel_um`. `skew` in [-0.3, 0.3] bends the curve (asymmetry between axes).
  PrandtlIshlinskii(double u_min, double u_max, double travel_um, double loop_width_fraction,
                    double skew, int n = 12);
  /// Applies input u (V), updating the operator states; returns displacement in um.
  double apply(double u);
  /// Output for input u without changing the state.
  double peek(double u) const;
  /// Resets all operators as if the input had come down from above to u (lower branch).
  void reset(double u);
  /// Measured loop width of a full sweep (max ascending/descending gap) / displacement range.
  static double measure_loop_width(PrandtlIshlinskii model, int samples = 301);

 private:
  double raw(double u, const std::vector<double>& state) const;
  double u_min_, u_max_, travel_um_, skew_;
  double p0_ = 0, scale_ = 1, offset_ = 0;
  std::vector<double> r_, p_, state_;
};

/// One piezo axis: hysteresis, creep ΔL(t) = ΔL0 [1 + γ lg(1 + t/0.1 s)] per voltage step, and a
/// first-order settling with time constant settle_ms. Times are world ns.
class PiezoAxis {
 public:
  PiezoAxis(PrandtlIshlinskii model, double creep_gamma, double settle_ms, double u0);
  void command(double volts, std::int64_t t_ns);
  double voltage() const { return voltage_; }
  /// True displacement (um) at time t_ns (t_ns >= time of last command for exactness).
  double displacement_um(std::int64_t t_ns) const;

 private:
  struct Step {
    std::int64_t t_ns;
    double dy_um;
  };
  PrandtlIshlinskii model_;
  double gamma_, settle_ns_;
  double voltage_;
  double base_um_ = 0;  ///< settled, creep-frozen part of old steps
  std::deque<Step> steps_;
};

/// Configuration of the three-axis stage.
struct PiezoStageConfig {
  double u_min_v = -20, u_max_v = 130;
  double travel_um = 100;
  std::array<double, 3> loop_width = {0.12, 0.135, 0.11};  ///< fraction of range, per axis
  std::array<double, 3> skew = {0.12, -0.08, 0.05};        ///< branch asymmetry, per axis
  double creep_gamma = 0.015;  ///< creep per decade of time (PI tutorial: 1-2 %)
  double settle_ms = 3.0;
  double initial_v = -20;
};

/// Three axes x, y, z. Thread safety: none (the World serialises access).
class PiezoStage {
 public:
  explicit PiezoStage(const PiezoStageConfig& cfg = {});
  void command(int axis, double volts, std::int64_t t_ns) { axes_.at(axis).command(volts, t_ns); }
  double voltage(int axis) const { return axes_.at(axis).voltage(); }
  double displacement_um(int axis, std::int64_t t_ns) const {
    return axes_.at(axis).displacement_um(t_ns);
  }

 private:
  std::vector<PiezoAxis> axes_;
};

}  // namespace semservo::sim
