#pragma once
/// The objective-lens focus curve: focus step <-> electronic working distance (thesis eq. 4.3,
/// figure 4.3). The thesis' printed quartic (table 4.1) cannot reproduce its own end points, so
/// the curve between the plateaus is a weak-lens hyperbola, 1/(Z + z0) linear in the step, which
/// is monotonic, continuous at both plateaus and steep at long WD like figure 4.3.
namespace semservo::core {

/// Monotonic, invertible focus curve. Thread safety: immutable after construction.
class FocusCurve {
 public:
  static constexpr double kStepAtMaxWd = 573;   ///< Z = max_wd for F <= 573 (eq. 4.3)
  static constexpr double kStepAtMinWd = 1218;  ///< Z = min_wd for F >= 1218 (eq. 4.3)
  static constexpr double kMaxWdMm = 50;
  static constexpr double kMinWdMm = 1;

  /// `curvature_mm` is z0: small values bend the curve more (0 = pure 1/Z), large values
  /// approach a straight line. Must be > 0.
  explicit FocusCurve(double curvature_mm = 10.0);

  /// Electronic working distance in mm for a (possibly fractional) focus step.
  double wd_mm(double focus_step) const;
  /// Inverse on [kStepAtMaxWd, kStepAtMinWd]; WD outside [1, 50] mm is clamped to the plateaus.
  double step_for_wd(double wd_mm) const;
  /// dZ/dF in mm per step (0 on the plateaus); negative inside.
  double slope_mm_per_step(double focus_step) const;
  double curvature_mm() const { return z0_; }

 private:
  double z0_;
  double inv_hi_;  ///< 1/(max_wd + z0)
  double inv_lo_;  ///< 1/(min_wd + z0)
};

}  // namespace semservo::core
