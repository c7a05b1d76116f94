// Visual servoing laws (thesis 5.4-5.5) as pure step functions.
#include "semservo/control/servo.hpp"

#include <fmt/format.h>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace semservo::control {

// ---------------------------------------------------------------- calibration

StageImageCalibration StageImageCalibration::from_pixel_size(double pixel_size_nm,
                                                             double rotation_deg, bool flip_y) {
  if (!(pixel_size_nm > 0)) throw std::invalid_argument("from_pixel_size: pixel size must be > 0");
  const double s = 1000.0 / pixel_size_nm;
  const double t = rotation_deg * M_PI / 180.0;
  Eigen::Matrix2d r;
  r << std::cos(t), std::sin(t), -std::sin(t), std::cos(t);
  Eigen::Matrix2d f = Eigen::Matrix2d::Identity();
  if (flip_y) f(1, 1) = -1;
  StageImageCalibration c;
  c.px_per_um = s * r * f;
  return c;
}

Eigen::Vector2d StageImageCalibration::stage_um(const Eigen::Vector2d& shift_px) const {
  return px_per_um.inverse() * shift_px;
}

double StageImageCalibration::rotation_deg() const {
  return std::atan2(-px_per_um(1, 0), px_per_um(0, 0)) * 180.0 / M_PI;
}

StageImageCalibration calibrate_stage_to_image(std::span<const Eigen::Vector2d> moves,
                                               std::span<const Eigen::Vector2d> shifts) {
  if (moves.size() != shifts.size() || moves.size() < 2)
    throw std::invalid_argument("calibrate_stage_to_image: need >= 2 moves with one shift each");
  Eigen::Matrix2d mm = Eigen::Matrix2d::Zero(), sm = Eigen::Matrix2d::Zero();
  double scale = 0;
  for (std::size_t i = 0; i < moves.size(); ++i) {
    mm += moves[i] * moves[i].transpose();
    sm += shifts[i] * moves[i].transpose();
    scale = std::max(scale, moves[i].squaredNorm());
  }
  if (std::abs(mm.determinant()) < 1e-6 * scale * scale)
    throw std::invalid_argument("calibrate_stage_to_image: moves must span both axes");
  StageImageCalibration c;
  c.px_per_um = sm * mm.inverse();
  if (!c.px_per_um.allFinite() || std::abs(c.px_per_um.determinant()) < 1e-12)
    throw std::invalid_argument("calibrate_stage_to_image: the image did not follow the moves");
  return c;
}

StageCalibrationPlan::StageCalibrationPlan(double step_um) {
  if (!(step_um > 0)) throw std::invalid_argument("StageCalibrationPlan: step must be > 0");
  targets_ = {{step_um, 0}, {-step_um, 0}, {0, step_um}, {0, -step_um}};
}

std::optional<Eigen::Vector2d> StageCalibrationPlan::next_target_um() const {
  if (done()) return std::nullopt;
  return targets_[index_];
}

void StageCalibrationPlan::tell_shift_px(const Eigen::Vector2d& shift_px) {
  if (done()) throw std::logic_error("StageCalibrationPlan: already done");
  shifts_.push_back(shift_px);
  ++index_;
}

StageImageCalibration StageCalibrationPlan::result() const {
  if (!done()) throw std::logic_error("StageCalibrationPlan: not done");
  return calibrate_stage_to_image(targets_, shifts_);
}

// ---------------------------------------------------------------- photometric

PhotometricFeature PhotometricFeature::from_image(const cv::Mat& image, int border, double sigma,
                                                  bool normalise, int downsample) {
  if (image.empty() || image.channels() != 1)
    throw std::invalid_argument("PhotometricFeature: need a non-empty single-channel image");
  if (border < 1 || 2 * border >= std::min(image.cols, image.rows))
    throw std::invalid_argument(
        fmt::format("PhotometricFeature: border {} px leaves no region "
                    "in a {}x{} image",
                    border, image.cols, image.rows));
  downsample = std::max(1, downsample);
  cv::Mat f;
  image.convertTo(f, CV_32F);
  PhotometricFeature out;
  out.region = cv::Rect(border, border, image.cols - 2 * border, image.rows - 2 * border);
  out.downsample = downsample;
  if (downsample > 1) {
    // Area-average the region, then work in the coarse grid (border and sigma scale with it).
    cv::Mat small;
    cv::resize(f, small, cv::Size(image.cols / downsample, image.rows / downsample), 0, 0,
               cv::INTER_AREA);
    f = small;
    border = std::max(1, border / downsample);
    sigma /= downsample;
  }
  if (sigma > 0) cv::GaussianBlur(f, f, cv::Size(0, 0), sigma, sigma, cv::BORDER_REFLECT);
  cv::Mat gx, gy;
  // Derivatives per full-resolution pixel.
  const double dscale = 1.0 / (8.0 * downsample);
  cv::Sobel(f, gx, CV_32F, 1, 0, 3, dscale, 0, cv::BORDER_REFLECT);
  cv::Sobel(f, gy, CV_32F, 0, 1, 3, dscale, 0, cv::BORDER_REFLECT);
  const cv::Rect inner(border, border, f.cols - 2 * border, f.rows - 2 * border);
  cv::Mat roi = f(inner);
  double mean = 0, stddev = 1;
  if (normalise) {
    cv::Scalar m, sd;
    cv::meanStdDev(roi, m, sd);
    mean = m[0];
    stddev = sd[0] > 1e-9 ? sd[0] : 1.0;
  }
  const int w = inner.width, h = inner.height;
  out.s.resize(static_cast<Eigen::Index>(w) * h);
  out.grad.resize(static_cast<Eigen::Index>(w) * h, 2);
  const float inv = static_cast<float>(1.0 / stddev);
  const float m0 = static_cast<float>(mean);
  for (int y = 0; y < h; ++y) {
    const float* pf = f.ptr<float>(y + border) + border;
    const float* px = gx.ptr<float>(y + border) + border;
    const float* py = gy.ptr<float>(y + border) + border;
    for (int x = 0; x < w; ++x) {
      const Eigen::Index k = static_cast<Eigen::Index>(y) * w + x;
      out.s(k) = (pf[x] - m0) * inv;
      out.grad(k, 0) = px[x] * inv;
      out.grad(k, 1) = py[x] * inv;
    }
  }
  return out;
}

PhotometricServo::PhotometricServo(const cv::Mat& desired, StageImageCalibration calibration,
                                   PhotometricOptions options)
    : calib_(calibration), options_(std::move(options)) {
  if (options_.blur_sigmas_px.empty()) options_.blur_sigmas_px = {0.0};
  for (double sigma : options_.blur_sigmas_px)
    desired_.push_back(PhotometricFeature::from_image(desired, options_.border_px, sigma,
                                                      options_.normalise, downsample_for(sigma)));
}

int PhotometricServo::downsample_for(double sigma_px) {
  return std::max(1, static_cast<int>(std::floor(sigma_px / 3.0)));
}

double PhotometricServo::cost(const cv::Mat& current, int level) const {
  const auto l =
      static_cast<std::size_t>(std::clamp(level, 0, static_cast<int>(desired_.size()) - 1));
  const auto cur =
      PhotometricFeature::from_image(current, options_.border_px, options_.blur_sigmas_px[l],
                                     options_.normalise, desired_[l].downsample);
  if (cur.s.size() != desired_[l].s.size())
    throw std::invalid_argument("PhotometricServo: current and desired images differ in size");
  return (cur.s - desired_[l].s).squaredNorm() / static_cast<double>(cur.s.size());
}

PhotometricStep PhotometricServo::step(const cv::Mat& current) {
  const auto l = static_cast<std::size_t>(level_);
  const PhotometricFeature& des = desired_[l];
  const auto cur = PhotometricFeature::from_image(
      current, options_.border_px, options_.blur_sigmas_px[l], options_.normalise, des.downsample);
  if (cur.s.size() != des.s.size())
    throw std::invalid_argument("PhotometricServo: current and desired images differ in size");
  const Eigen::VectorXf e = cur.s - des.s;  // eq. 5.14
  Eigen::MatrixX2f g;
  switch (options_.gradient) {
    case GradientSource::desired:
      g = des.grad;
      break;
    case GradientSource::current:
      g = cur.grad;
      break;
    case GradientSource::mean:
      g = 0.5f * (des.grad + cur.grad);
      break;
  }
  // L_I = -grad(I) J (eq. 5.22 under parallel projection); H = L^T L, b = L^T e.
  const Eigen::Matrix2f jf = calib_.px_per_um.cast<float>();
  const Eigen::MatrixX2f L = -(g * jf);
  const Eigen::Matrix2d H = (L.transpose() * L).cast<double>();
  const Eigen::Vector2d b = (L.transpose() * e).cast<double>();
  PhotometricStep out;
  out.level = level_;
  out.sigma_px = options_.blur_sigmas_px[l];
  out.cost = e.squaredNorm() / static_cast<double>(e.size());
  out.correlation = 1.0 - out.cost / 2.0;
  const bool finest = level_ + 1 >= static_cast<int>(desired_.size());
  if (std::abs(H.determinant()) < 1e-12 * (1.0 + H.squaredNorm())) {
    out.error_px = 1e9;  // a featureless region gives no direction
    return out;
  }
  const Eigen::Vector2d d_gn = -H.ldlt().solve(b);
  Eigen::Matrix2d hlm = H;
  hlm.diagonal() *= (1.0 + options_.mu);
  out.d_um = -options_.lambda * hlm.ldlt().solve(b);  // eq. 5.25
  const double max_px = options_.max_step_sigmas * std::max(options_.blur_sigmas_px[l], 2.0);
  const double step_px = (calib_.px_per_um * out.d_um).norm();
  if (step_px > max_px) out.d_um *= max_px / step_px;
  const double predicted_px = (calib_.px_per_um * d_gn).norm();
  out.error_px = finest ? predicted_px : std::max(predicted_px, out.sigma_px);
  // Downsampled levels scale e'e by the sample count, not the error: correlation is comparable.
  if (!finest && predicted_px < options_.advance_ratio * out.sigma_px &&
      (!options_.normalise || out.correlation > options_.min_correlation))
    ++level_;
  return out;
}

// ---------------------------------------------------------------- Fourier

double AdaptiveGain::operator()(double e) const {
  const double span = lambda_0 - lambda_inf;
  if (std::abs(span) < 1e-12) return lambda_0;
  return span * std::exp(-std::abs(slope_0) * e / std::abs(span)) + lambda_inf;
}

FourierServo::FourierServo(StageImageCalibration calibration, FourierOptions options)
    : calib_(calibration), options_(options) {}

double FourierServo::error_px(const MeasuredMotion& m) { return std::hypot(m.dx_px, m.dy_px); }

FourierStep FourierServo::step(const MeasuredMotion& m, double t_s) const {
  if (!(t_s > 0)) throw std::invalid_argument("FourierServo::step: sampling time must be > 0");
  FourierStep out;
  const Eigen::Vector2d tau(m.dx_px, m.dy_px);  // e = s - s* with s* = 0 (eq. 5.39)
  out.error_px = tau.norm();
  out.lambda = options_.gain(out.error_px);
  // eq. 5.43 with L_v = I: the content must move by -lambda tau.
  Eigen::Vector2d d = -out.lambda * calib_.stage_um(tau);
  if (d.norm() > options_.max_step_um) d *= options_.max_step_um / d.norm();
  out.d_um = d;
  out.v_um_per_s = d / t_s;
  out.d_theta_deg = -options_.lambda_omega * m.theta_deg;  // eq. 5.42, rotational part
  return out;
}

// ---------------------------------------------------------------- velocity -> voltage

DisplacementIntegrator::DisplacementIntegrator(Eigen::Vector2d d0, bool average)
    : d_(d0), average_(average) {}

Eigen::Vector2d DisplacementIntegrator::tell_velocity(const Eigen::Vector2d& v, double t_s) {
  const Eigen::Vector2d v_avg = average_ ? Eigen::Vector2d(0.5 * (v_prev_ + v)) : v;  // eq. 5.26
  v_prev_ = v;
  d_ += v_avg * t_s;  // eq. 5.27
  return d_;
}

Eigen::Vector2d DisplacementIntegrator::tell_displacement(const Eigen::Vector2d& d) {
  d_ += d;
  return d_;
}

void DisplacementIntegrator::clamp(const Eigen::Vector2d& lo, const Eigen::Vector2d& hi) {
  d_ = d_.cwiseMax(lo).cwiseMin(hi);
}

StageVoltageMap::StageVoltageMap(PiCompensator x, PiCompensator y)
    : x_(std::move(x)), y_(std::move(y)) {}

void StageVoltageMap::reset(const Eigen::Vector2d& v) {
  x_.reset(v.x());
  y_.reset(v.y());
}

Eigen::Vector2d StageVoltageMap::predicted_um() const {
  return {x_.predicted_um(), y_.predicted_um()};
}

Eigen::Vector2d StageVoltageMap::voltages_for_um(const Eigen::Vector2d& d) {
  return {x_.voltage_for_um(d.x()), y_.voltage_for_um(d.y())};
}

std::pair<Eigen::Vector2d, Eigen::Vector2d> StageVoltageMap::reachable_um() const {
  const auto& mx = x_.model();
  const auto& my = y_.model();
  return {{x_.peek_um(mx.u_min_v), y_.peek_um(my.u_min_v)},
          {x_.peek_um(mx.u_max_v), y_.peek_um(my.u_max_v)}};
}

// ---------------------------------------------------------------- convergence

std::string_view to_string(ServoState s) noexcept {
  switch (s) {
    case ServoState::running:
      return "running";
    case ServoState::converged:
      return "converged";
    case ServoState::diverged:
      return "diverged";
    case ServoState::failed:
      return "failed";
  }
  return "unknown";
}

ConvergenceMonitor::ConvergenceMonitor(ConvergenceOptions options) : options_(options) {}

ServoState ConvergenceMonitor::tell(double e, bool usable) {
  if (state_ != ServoState::running) return state_;
  if (!usable) {
    if (++lost_ > options_.max_lost_frames) {
      state_ = ServoState::failed;
      reason_ = fmt::format(
          "{} consecutive unusable frames (lost, stale or refused by the "
          "quality gate)",
          lost_);
    }
    return state_;
  }
  lost_ = 0;
  ++iterations_;
  if (!std::isfinite(e)) {
    state_ = ServoState::failed;
    reason_ = "the error is not a finite number";
    return state_;
  }
  best_ = std::min(best_, e);
  if (e > options_.max_error_px) {
    state_ = ServoState::diverged;
    reason_ = fmt::format("error {:.3f} px exceeds the limit {:.1f} px", e, options_.max_error_px);
    return state_;
  }
  below_ = e < options_.threshold_px ? below_ + 1 : 0;
  if (below_ >= options_.frames_below) {
    state_ = ServoState::converged;
    reason_ = fmt::format("error below {} px for {} frames", options_.threshold_px, below_);
    return state_;
  }
  above_ = e > options_.divergence_ratio * std::max(best_, options_.threshold_px) ? above_ + 1 : 0;
  if (above_ >= options_.divergence_frames) {
    state_ = ServoState::diverged;
    reason_ = fmt::format("error {:.3f} px stayed above {} x the best {:.3f} px for {} frames", e,
                          options_.divergence_ratio, best_, above_);
    return state_;
  }
  if (iterations_ >= options_.max_iterations) {
    state_ = ServoState::failed;
    reason_ = fmt::format("not converged within {} iterations (error {:.3f} px)", iterations_, e);
  }
  return state_;
}

// ---------------------------------------------------------------- settling

SettlingMonitor::SettlingMonitor(SettlingOptions options, std::int64_t converged_ns)
    : options_(options), converged_ns_(converged_ns), window_ns_(converged_ns) {
  if (!(options_.threshold_px > 0) || options_.window_ns < 0 ||
      options_.max_ns < options_.window_ns)
    throw std::invalid_argument("SettlingMonitor: threshold must be > 0 and 0 <= window <= max");
}

SettlingState SettlingMonitor::tell(std::int64_t scan_start_ns, std::int64_t scan_end_ns,
                                    double e) {
  if (state_ != SettlingState::holding) return state_;
  ++frames_;
  residual_px_ = e;
  residual_after_ms_ = static_cast<double>(scan_start_ns - converged_ns_) * 1e-6;
  const bool below = e < options_.threshold_px;  // NaN is not below
  if (below && scan_start_ns >= window_ns_ + options_.window_ns) {
    state_ = SettlingState::settled;
    reason_ = fmt::format("error {:.3f} px below {} px {:.0f} ms after convergence", e,
                          options_.threshold_px, residual_after_ms_);
    return state_;
  }
  if (!below) window_ns_ = scan_end_ns;  // past the threshold again: the window reopens
  if (scan_start_ns - converged_ns_ >= options_.max_ns) {
    state_ = SettlingState::not_settled;
    reason_ = fmt::format(
        "the error did not stay below {} px for {} ms of scan time within {} ms of "
        "convergence ({:.3f} px {:.0f} ms after it)",
        options_.threshold_px, options_.window_ns / 1'000'000, options_.max_ns / 1'000'000, e,
        residual_after_ms_);
  }
  return state_;
}

}  // namespace semservo::control
