#include "semservo/core/focus_curve.hpp"

#include <algorithm>
#include <stdexcept>

namespace semservo::core {

FocusCurve::FocusCurve(double curvature_mm) : z0_(curvature_mm) {
  if (!(curvature_mm > 0)) throw std::invalid_argument("FocusCurve: curvature_mm must be > 0");
  inv_hi_ = 1.0 / (kMaxWdMm + z0_);
  inv_lo_ = 1.0 / (kMinWdMm + z0_);
}

double FocusCurve::wd_mm(double f) const {
  if (f <= kStepAtMaxWd) return kMaxWdMm;
  if (f >= kStepAtMinWd) return kMinWdMm;
  const double u = (f - kStepAtMaxWd) / (kStepAtMinWd - kStepAtMaxWd);
  return 1.0 / (inv_hi_ + u * (inv_lo_ - inv_hi_)) - z0_;
}

double FocusCurve::step_for_wd(double wd) const {
  wd = std::clamp(wd, kMinWdMm, kMaxWdMm);
  const double u = (1.0 / (wd + z0_) - inv_hi_) / (inv_lo_ - inv_hi_);
  return kStepAtMaxWd + u * (kStepAtMinWd - kStepAtMaxWd);
}

double FocusCurve::slope_mm_per_step(double f) const {
  if (f <= kStepAtMaxWd || f >= kStepAtMinWd) return 0.0;
  const double z = wd_mm(f) + z0_;
  // Z + z0 = 1/g(u), dZ/du = -(Z + z0)^2 * g'(u)
  return -z * z * (inv_lo_ - inv_hi_) / (kStepAtMinWd - kStepAtMaxWd);
}

}  // namespace semservo::core
