#pragma once
// Helpers shared by the simulator tests: image statistics measured independently of the
// simulator's internals, so the tests compare rendered images with ground truth.
#include <cmath>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "semservo/sim/world.hpp"

namespace simtest {

inline semservo::sim::WorldConfig quiet(const char* specimen) {
  semservo::sim::WorldConfig c;
  c.specimen = specimen;
  c.drift = "none";
  c.seed = 7;
  return c;
}

inline cv::Mat to_float(const cv::Mat& m) {
  cv::Mat f;
  m.convertTo(f, CV_64F);
  return f;
}

inline cv::Mat acquire(semservo::sim::World& w) {
  auto r = w.acquire();
  if (!r) throw std::runtime_error(r.error().message());
  return (*r)->image;
}

/// Sub-pixel translation of b relative to a (content of a moved by +shift appears in b).
inline cv::Point2d shift_between(const cv::Mat& a, const cv::Mat& b) {
  cv::Mat fa = to_float(a), fb = to_float(b), win;
  cv::createHanningWindow(win, fa.size(), CV_64F);
  return cv::phaseCorrelate(fa, fb, win);
}

/// Normalised variance sharpness (thesis eq. 3.14).
inline double normalized_variance(const cv::Mat& img) {
  cv::Scalar mean, sd;
  cv::meanStdDev(img, mean, sd);
  return mean[0] > 0 ? sd[0] * sd[0] / mean[0] : 0.0;
}

/// Radially averaged power spectrum (Hann-windowed, mean removed), bins of 1/N cycles/px.
inline std::vector<double> radial_power(const cv::Mat& img) {
  cv::Mat f = to_float(img);
  f -= cv::mean(f)[0];
  cv::Mat win;
  cv::createHanningWindow(win, f.size(), CV_64F);
  f = f.mul(win);
  cv::Mat spec;
  cv::dft(f, spec, cv::DFT_COMPLEX_OUTPUT);
  const int n = f.cols;
  std::vector<double> p(static_cast<std::size_t>(n / 2), 0.0), cnt(p.size(), 0.0);
  for (int y = 0; y < f.rows; ++y)
    for (int x = 0; x < f.cols; ++x) {
      const double fx = x < n / 2 ? x : x - n, fy = y < f.rows / 2 ? y : y - f.rows;
      const auto r = static_cast<std::size_t>(std::lround(std::hypot(fx, fy * n / f.rows)));
      if (r >= p.size()) continue;
      const cv::Vec2d v = spec.at<cv::Vec2d>(y, x);
      p[r] += v[0] * v[0] + v[1] * v[1];
      cnt[r] += 1;
    }
  for (std::size_t i = 0; i < p.size(); ++i) p[i] = cnt[i] > 0 ? p[i] / cnt[i] : 0.0;
  return p;
}

/// Extra Gaussian blur variance (px^2) of `img` relative to `ref` from the ratio of their
/// radial spectra: P/P_ref = c * exp(-4 pi^2 dvar f^2), fitted for f in [f_lo, f_hi] cycles/px.
inline double extra_blur_variance(const std::vector<double>& p, const std::vector<double>& ref,
                                  int n, double f_lo, double f_hi) {
  double sx = 0, sy = 0, sxx = 0, sxy = 0, k = 0;
  for (std::size_t i = 1; i < p.size(); ++i) {
    const double f = static_cast<double>(i) / n;
    if (f < f_lo || f > f_hi || p[i] <= 0 || ref[i] <= 0) continue;
    const double x = f * f, y = std::log(p[i] / ref[i]);
    if (y < -12) continue;  // below the float noise floor
    sx += x, sy += y, sxx += x * x, sxy += x * y, k += 1;
  }
  const double slope = (k * sxy - sx * sy) / (k * sxx - sx * sx);
  return -slope / (4 * M_PI * M_PI);
}

}  // namespace simtest
