// Constant-velocity drift model fitted by weighted least squares over a sliding window.
#include "semservo/vision/drift_model.hpp"

#include <cmath>
#include <stdexcept>

namespace semservo::vision {

LinearDriftModel::LinearDriftModel(std::size_t window) : window_(window) {
  if (window_ < 2) throw std::invalid_argument("LinearDriftModel: window must be >= 2");
}

void LinearDriftModel::add(const DriftSample& s) {
  if (!(s.weight > 0) || !std::isfinite(s.t_s) || !std::isfinite(s.dx_px) ||
      !std::isfinite(s.dy_px))
    throw std::invalid_argument("LinearDriftModel: sample needs finite values and weight > 0");
  if (!samples_.empty() && s.t_s < samples_.back().t_s)
    throw std::invalid_argument("LinearDriftModel: sample time goes backwards");
  samples_.push_back(s);
  while (samples_.size() > window_) samples_.pop_front();
}

void LinearDriftModel::reset() { samples_.clear(); }

DriftPrediction LinearDriftModel::predict(double t_s) const {
  DriftPrediction p;
  p.samples = samples_.size();
  if (samples_.empty()) return p;
  // Weighted least squares of x(t) = a + b (t - t_mean), per axis.
  double sw = 0, st = 0;
  for (const auto& s : samples_) {
    sw += s.weight;
    st += s.weight * s.t_s;
  }
  const double tm = st / sw;
  double stt = 0, sx = 0, sy = 0, sr = 0, stx = 0, sty = 0, str = 0;
  for (const auto& s : samples_) {
    const double d = s.t_s - tm;
    stt += s.weight * d * d;
    sx += s.weight * s.dx_px;
    sy += s.weight * s.dy_px;
    sr += s.weight * s.rotation_deg;
    stx += s.weight * d * s.dx_px;
    sty += s.weight * d * s.dy_px;
    str += s.weight * d * s.rotation_deg;
  }
  const double ax = sx / sw, ay = sy / sw, ar = sr / sw;
  if (stt > 0) {
    p.vx_px_per_s = stx / stt;
    p.vy_px_per_s = sty / stt;
    p.vrot_deg_per_s = str / stt;
  }
  const double dt = t_s - tm;
  p.dx_px = ax + p.vx_px_per_s * dt;
  p.dy_px = ay + p.vy_px_per_s * dt;
  p.rotation_deg = ar + p.vrot_deg_per_s * dt;
  return p;
}

}  // namespace semservo::vision
