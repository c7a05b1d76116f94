#pragma once
/// Piezo hysteresis models for feed-forward compensation (thesis 5.3.2): the thesis' per-branch
/// voltage(displacement) polynomials (eq. 5.9-5.12), and a Prandtl-Ishlinskii (PI) model with
/// its analytic inverse, identified by non-negative least squares from a voltage sweep with
/// measured displacements. Pure computations, no I/O.
#include <algorithm>
#include <array>
#include <span>
#include <vector>

namespace semservo::control {

// ---------------------------------------------------------------- thesis polynomials (5.9-5.12)

/// V = a[0] d^4 + a[1] d^3 + a[2] d^2 + a[3] d + a[4], d in um, V in volts (eq. 5.9).
struct BranchPolynomial {
  std::array<double, 5> a{};
  double voltage_v(double d_um) const;
};

/// Ascending (displacement increasing) and descending branches of one axis.
struct AxisPolynomials {
  BranchPolynomial ascending;
  BranchPolynomial descending;
};

/// Coefficients the thesis measured with a laser interferometer (tables 5.1 and 5.2).
AxisPolynomials thesis_polynomials_x();
AxisPolynomials thesis_polynomials_y();

/// The thesis identification sweep: lo -> hi -> lo in `step_v` steps (-19 -> 110 -> -19 V).
std::vector<double> sweep_voltages(double lo_v = -19.0, double hi_v = 110.0, double step_v = 1.0);

/// Least-squares fit of V(d) by a 4th-order polynomial. Throws std::invalid_argument with fewer
/// than 5 samples or mismatched sizes.
BranchPolynomial fit_branch_polynomial(std::span<const double> d_um, std::span<const double> v);

/// Splits a sweep into its ascending and descending halves (by the sign of the voltage change)
/// and fits each branch (the turning point belongs to both).
AxisPolynomials fit_sweep_polynomials(std::span<const double> v, std::span<const double> d_um);

/// Feed-forward with the thesis polynomials: picks the branch from the direction of the desired
/// displacement change (eq. 5.9-5.12) and clamps to [min_v, max_v].
class PolynomialCompensator {
 public:
  PolynomialCompensator(AxisPolynomials poly, double min_v, double max_v);
  double voltage_for_um(double desired_um);

 private:
  AxisPolynomials poly_;
  double min_v_, max_v_;
  double last_um_ = 0;
  bool ascending_ = true;
  bool first_ = true;
};

// ---------------------------------------------------------------- Prandtl-Ishlinskii

/// Backlash (play) operator: y(k) = max(u(k) - r, min(u(k) + r, y(k-1))).
struct PlayOperator {
  double r = 0;
  double state = 0;
  double apply(double u) {
    state = std::max(u - r, std::min(u + r, state));
    return state;
  }
  double peek(double u) const { return std::max(u - r, std::min(u + r, state)); }
};

/// Classical PI model y = sum_i p_i F_{r_i}[u] with r_0 = 0 (so p_0 is the linear gain) and
/// increasing thresholds. Stateful; thread safety: none.
class PrandtlIshlinskii {
 public:
  PrandtlIshlinskii() = default;
  /// Throws std::invalid_argument unless r is increasing from r[0] = 0, sizes match, p[0] > 0.
  PrandtlIshlinskii(std::vector<double> r, std::vector<double> p);
  double apply(double u);
  double peek(double u) const;
  /// Sets every operator's state as if the input had rested at u (no memory of a direction).
  void reset(double u = 0.0);
  /// Sets the states as if the input had come down from far above to u (the lower branch of the
  /// major loop), where a stage is after being driven down to its start voltage.
  void reset_from_above(double u);
  /// Analytic inverse (Kuhnen): again a PI model, with r'_i = sum_{j<=i} p_j (r_i - r_j) and
  /// p'_0 = 1/p_0, p'_i = -p_i / ((sum_{j<=i} p_j)(sum_{j<i} p_j)). Valid for p_i >= 0.
  PrandtlIshlinskii inverse() const;
  const std::vector<double>& thresholds() const { return r_; }
  const std::vector<double>& weights() const { return p_; }

 private:
  std::vector<double> r_;
  std::vector<double> p_;
  std::vector<PlayOperator> ops_;
};

/// Identified model of one axis, in physical units:
///   z = bias + PI[u - u0] + c2 (u - u0)^2 + c3 (u - u0)^3,   y_um = z + k z^2
/// The quadratic output map (k) and the input polynomial (c2, c3) absorb the curvature of real
/// branches (thesis fig. 5.7, where ascending and descending curves differ in shape); with all
/// three zero it is the classical PI model, which has an analytic inverse.
struct HysteresisModel {
  double u0_v = 0;  ///< input at the start of the identification sweep
  double bias_um = 0;
  PrandtlIshlinskii pi;
  double c2 = 0, c3 = 0;
  double k_per_um = 0;                  ///< output map curvature
  double u_min_v = -20, u_max_v = 130;  ///< valid input range (for inversion)
  bool start_from_above = true;  ///< operators start on the lower branch (see reset_from_above)
  /// Output for the inner value z.
  double output_um(double z) const { return z + k_per_um * z * z; }
};

struct PiIdentificationOptions {
  int operators = 12;             ///< play operators including r = 0
  bool polynomial_terms = false;  ///< fit c2, c3
  bool output_map = true;         ///< fit k (1-D search around the linear model)
  /// Thresholds span [0, threshold_span * (u_max - u_min) / 2); 1 covers a full sweep.
  double threshold_span = 1.0;
  /// The sweep starts after the stage came down to its first voltage (the thesis returns the
  /// platform to -19 V before each run), so operators start on the lower branch; false: at rest.
  bool start_from_above = true;
};

/// Fits a HysteresisModel to an input sequence u (V) and measured outputs y (um) that start at
/// rest (e.g. a sweep from its lowest voltage). Weights p_i >= 0 by non-negative least squares.
/// Throws std::invalid_argument on mismatched sizes or fewer samples than parameters.
HysteresisModel identify_prandtl_ishlinskii(std::span<const double> u_v,
                                            std::span<const double> y_um,
                                            const PiIdentificationOptions& options = {});

/// Replays a model over an input sequence from rest (prediction, residual analysis).
std::vector<double> simulate(const HysteresisModel& model, std::span<const double> u_v);

/// Feed-forward compensator: the voltage that makes the model output the desired displacement,
/// found by monotone bisection on the current operator states, which then advance with it.
/// Thread safety: none.
class PiCompensator {
 public:
  explicit PiCompensator(HysteresisModel model);
  /// Voltage to command for a desired displacement (clamped to the model's input range).
  double voltage_for_um(double desired_um);
  /// What the model predicts after the last voltage_for_um (or reset).
  double predicted_um() const { return predicted_um_; }
  /// What the model would output for voltage u from the current state (no state change).
  double peek_um(double u_v) const;
  /// Puts the operators where the stage is after being driven down to voltage u (lower branch),
  /// or at rest there when `from_above` is false.
  void reset(double u_v, bool from_above = true);
  /// Records that a voltage was commanded outside this compensator (keeps the states in sync).
  void observe_voltage(double u_v);
  /// Re-measures the zero point: shifts the model's bias so that its output in the current state
  /// is `measured_um` (a displacement measured from images in the identification's frame). Creep
  /// of earlier moves shifts an open-loop stage's zero point by a fraction of a percent of the
  /// range per decade of time; feed-forward alone cannot see it.
  void rezero(double measured_um);
  const HysteresisModel& model() const { return model_; }

 private:
  double output_for(double u_v, bool commit);
  HysteresisModel model_;
  double predicted_um_ = 0;
  double last_v_ = 0;
};

/// Maximum |a - b| over the sequences divided by the range of `reference`; the usual hysteresis
/// figure (loop width or residual as a fraction of the displacement range).
double max_error_fraction(std::span<const double> a, std::span<const double> b,
                          std::span<const double> reference);
/// Loop width of a lo->hi->lo sweep: max gap between the branches at equal input / output range.
double loop_width_fraction(std::span<const double> u_v, std::span<const double> y_um);

/// Non-negative least squares (Lawson-Hanson) min |A x - b| with x_j >= 0 where constrained[j];
/// other variables are free. Exposed for tests.
std::vector<double> nnls(const std::vector<std::vector<double>>& a_rows, std::span<const double> b,
                         const std::vector<bool>& constrained);

}  // namespace semservo::control
