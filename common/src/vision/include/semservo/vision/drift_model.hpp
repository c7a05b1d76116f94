#pragma once
/// Drift prediction between estimates: a constant-velocity model fitted by least squares over a
/// sliding window of recent estimates (the thesis finds drift close to linear in time, section
/// 3.4.5). Pure, no I/O. Thread safety: none (one per drift task).
#include <cstddef>
#include <deque>

namespace semservo::vision {

/// One drift observation: time and displacement of the content relative to the reference.
struct DriftSample {
  double t_s = 0;
  double dx_px = 0;
  double dy_px = 0;
  double rotation_deg = 0;
  double weight = 1;  ///< e.g. the registration confidence; must be > 0
};

/// Predicted drift at a time, with the fitted velocity.
struct DriftPrediction {
  double dx_px = 0, dy_px = 0, rotation_deg = 0;
  double vx_px_per_s = 0, vy_px_per_s = 0, vrot_deg_per_s = 0;
  std::size_t samples = 0;  ///< how many observations the fit used (0 = nothing known)
};

/// Constant-velocity (linear in time) drift model over the last `window` samples.
class LinearDriftModel {
 public:
  explicit LinearDriftModel(std::size_t window = 10);
  /// Adds an observation; times must not go backwards (throws std::invalid_argument).
  void add(const DriftSample& s);
  /// Predicts at t_s. With one sample: that sample (zero velocity); with none: zeros.
  DriftPrediction predict(double t_s) const;
  void reset();
  std::size_t size() const { return samples_.size(); }

 private:
  std::size_t window_;
  std::deque<DriftSample> samples_;
};

}  // namespace semservo::vision
