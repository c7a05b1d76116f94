// Rotation and scale from the log-polar Fourier magnitude (thesis eq. 5.34-5.37), then
// translation by phase correlation, then ECC refinement.
#include <chrono>
#include <cmath>
#include <string>

#include <opencv2/imgproc.hpp>
#include <opencv2/video/tracking.hpp>

#include "registration_engines.hpp"
#include "registration_internal.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::vision {
namespace {

cv::Matx33d to33(const cv::Mat& m23) {
  cv::Mat d;
  m23.convertTo(d, CV_64F);
  return cv::Matx33d(d.at<double>(0, 0), d.at<double>(0, 1), d.at<double>(0, 2), d.at<double>(1, 0),
                     d.at<double>(1, 1), d.at<double>(1, 2), 0, 0, 1);
}

}  // namespace

namespace detail {

LogPolarSpectrum::LogPolarSpectrum(const LogPolarOptions& options,
                                   const PhaseCorrelationOptions& phase)
    : options_(options), lp_([&] {
        PhaseCorrelationOptions o = phase;
        o.measure_plans = false;  // one-off sizes: planning would cost more than it saves
        o.min_peak_significance = std::min(phase.min_peak_significance, 6.0);
        o.band_fraction = 1.0;
        o.max_shift_fraction = 0.5;
        return o;
      }()) {
  if (options_.angle_bins < 64) throw std::invalid_argument("log-polar: angle_bins must be >= 64");
}

// Centred Fourier magnitude of the Hann-windowed, standardised region, with the
// Reddy-Chatterji high-pass emphasis so that the low-frequency blob does not dominate, resampled
// on the log-polar grid (eq. 5.37): rows = angle over 360 deg, columns = log radius from col0.
cv::Mat LogPolarSpectrum::log_polar(const cv::Mat& region) {
  cv::Scalar mean, sd;
  cv::meanStdDev(region, mean, sd);
  cv::Mat f = (region - mean[0]) / (sd[0] > 0 ? sd[0] : 1.0);
  f = f.mul(hann_);
  cv::Mat planes[] = {f, cv::Mat::zeros(f.size(), CV_32F)};
  cv::Mat complex;
  cv::merge(planes, 2, complex);
  cv::dft(complex, complex);
  cv::split(complex, planes);
  cv::Mat mag;
  cv::magnitude(planes[0], planes[1], mag);
  // fftshift, times the emphasis
  const int cx = mag.cols / 2, cy = mag.rows / 2;
  cv::Mat shifted(mag.size(), mag.type());
  for (int y = 0; y < mag.rows; ++y) {
    const float* src = mag.ptr<float>(y);
    float* dst = shifted.ptr<float>((y + cy) % mag.rows);
    for (int x = 0; x < mag.cols; ++x) dst[(x + cx) % mag.cols] = src[x];
  }
  shifted = shifted.mul(emphasis_);
  cv::Mat lp;
  const int flags = cv::INTER_LINEAR | cv::WARP_FILL_OUTLIERS | cv::WARP_POLAR_LOG;
  cv::warpPolar(shifted, lp, cv::Size(nrho_, options_.angle_bins), centre_, max_radius_, flags);
  return lp(band_).clone();
}

void LogPolarSpectrum::set_reference(const cv::Mat& region) {
  if (region.cols < 32 || region.rows < 32)
    throw std::invalid_argument("log-polar: region must be at least 32x32 px");
  // The spectrum is computed when first needed: the rotation guard asks for it rarely.
  pending_ = region.clone();
  have_ref_ = true;
  ready_ = false;
}

void LogPolarSpectrum::prepare() {
  const cv::Mat& region = pending_;
  if (region.size() != size_) {
    size_ = region.size();
    cv::createHanningWindow(hann_, size_, CV_32F);
    emphasis_.create(size_, CV_32F);
    const int cx = size_.width / 2, cy = size_.height / 2;
    for (int y = 0; y < size_.height; ++y) {
      const double eta = (y - cy) / static_cast<double>(size_.height);
      float* e = emphasis_.ptr<float>(y);
      for (int x = 0; x < size_.width; ++x) {
        const double xi = (x - cx) / static_cast<double>(size_.width);
        const double X = std::cos(M_PI * xi) * std::cos(M_PI * eta);
        e[x] = static_cast<float>((1 - X) * (2 - X));
      }
    }
    centre_ = cv::Point2f(size_.width / 2.0f, size_.height / 2.0f);
    max_radius_ = 0.5 * std::min(size_.width, size_.height);
    nrho_ = std::min(size_.width, size_.height) / 2;  // 256 for 512 px: FFT-friendly sizes
    klog_ = nrho_ / std::log(max_radius_);            // column = klog * ln(radius)
    const int col0 =
        static_cast<int>(std::ceil(klog_ * std::log(4.0)));  // drop radii < 4 (DC, window)
    band_ = cv::Rect(col0, 0, nrho_ - col0, options_.angle_bins);
  }
  lp_.set_reference(log_polar(region));
  ready_ = true;
}

RotationScale LogPolarSpectrum::estimate(const cv::Mat& region) {
  if (!have_ref_) throw std::logic_error("log-polar: no reference set");
  if (region.size() != pending_.size())
    throw std::invalid_argument("log-polar: reference and current differ in size");
  if (!ready_) prepare();
  RotationScale out;
  const Registration rs = lp_.estimate(log_polar(region));
  out.confidence = rs.confidence;
  if (!rs.ok) {
    out.reason = "log-polar spectrum: " + rs.reason;
    return out;
  }
  // A rotation of the image by theta rotates its magnitude spectrum by theta (eq. 5.36); on the
  // polar grid that is a shift along the angle rows. Image growth by s shrinks the spectrum.
  out.ok = true;
  out.rotation_deg = -rs.dy_px * 360.0 / options_.angle_bins;
  out.scale = std::exp(-rs.dx_px / klog_);
  return out;
}

}  // namespace detail

Registration register_log_polar(const cv::Mat& reference, const cv::Mat& current, cv::Rect roi,
                                const LogPolarOptions& options,
                                const PhaseCorrelationOptions& phase) {
  const auto t0 = std::chrono::steady_clock::now();
  const cv::Rect r = detail::checked_roi(reference, roi, "reference");
  detail::checked_roi(current, r, "current");
  if (reference.size() != current.size())
    throw std::invalid_argument("log-polar: reference and current differ in size");
  if (r.width < 32 || r.height < 32)
    throw std::invalid_argument("log-polar: region must be at least 32x32 px");
  Registration out;
  out.method = "logpolar";
  auto finish = [&](Registration& res) -> Registration& {
    res.elapsed_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    return res;
  };
  const cv::Mat ref = detail::to_float(reference, r);
  const cv::Mat cur = detail::to_float(current, r);
  detail::LogPolarSpectrum spectrum(options, phase);
  spectrum.set_reference(ref);
  const detail::RotationScale rs = spectrum.estimate(cur);
  if (!rs.ok) {
    out.confidence = rs.confidence;
    out.reason = rs.reason;
    return finish(out);
  }
  const double theta = rs.rotation_deg;
  const double s = rs.scale;
  if (s > options.max_scale_change || s < 1.0 / options.max_scale_change) {
    out.reason = "scale change " + detail::fmt(s, 3) + " outside the allowed range";
    return finish(out);
  }
  // The magnitude spectrum is symmetric: theta and theta + 180 deg both fit; translation
  // phase correlation decides.
  PhaseCorrelator pc(phase);
  pc.set_reference(ref);
  const cv::Point2f cr((r.width - 1) / 2.0f, (r.height - 1) / 2.0f);
  Registration best;
  cv::Matx33d best_rs;
  for (double cand : {theta, theta + 180.0}) {
    while (cand > 180) cand -= 360;
    while (cand <= -180) cand += 360;
    const cv::Matx33d Hrs = to33(cv::getRotationMatrix2D(cr, cand, s));
    cv::Mat derot;
    cv::warpPerspective(cur, derot, cv::Mat(Hrs), cur.size(),
                        cv::INTER_LINEAR | cv::WARP_INVERSE_MAP, cv::BORDER_REFLECT);
    Registration t = pc.estimate(derot);
    if (t.ok && (!best.ok || t.confidence > best.confidence)) {
      best = t;
      best_rs = Hrs;
    }
  }
  if (!best.ok) {
    out.reason = "translation after derotation: no significant correlation peak";
    return finish(out);
  }
  cv::Matx33d H_roi = best_rs * best.H;  // H = H_rs * T(residual)
  out.confidence = best.confidence;
  if (options.refine_ecc) {
    cv::Mat warp(2, 3, CV_32F);
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 3; ++j) warp.at<float>(i, j) = static_cast<float>(H_roi(i, j));
    const int motion = std::abs(s - 1.0) > 0.002 ? cv::MOTION_AFFINE : cv::MOTION_EUCLIDEAN;
    try {
      cv::findTransformECC(
          ref, cur, warp, motion,
          cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 60, 1e-5),
          cv::noArray(), 5);
      H_roi = to33(warp);
    } catch (const cv::Exception&) {
      // Keep the log-polar estimate; ECC did not converge on this pair.
    }
  }
  const cv::Matx33d T(1, 0, r.x, 0, 1, r.y, 0, 0, 1);
  out.ok = true;
  out.H = T * H_roi * T.inv();
  decompose_homography(out, cv::Point2d(r.x + (r.width - 1) / 2.0, r.y + (r.height - 1) / 2.0));
  return finish(out);
}

}  // namespace semservo::vision
