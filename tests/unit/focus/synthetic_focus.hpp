#pragma once
// A synthetic focus model for tests that must not depend on the simulator: a seeded textured
// image, blurred through its spectrum by a Gaussian whose sigma grows with |step - best|, plus
// Gaussian noise; sharpness is scored by the library's own functions.
#include <cmath>
#include <cstdint>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/control/autofocus.hpp"
#include "semservo/vision/sharpness.hpp"

namespace semservo::test {

/// Multi-scale texture in grey levels: mean `mean`, std about `contrast`.
inline cv::Mat make_texture(int size, std::uint64_t seed, double mean = 110, double contrast = 35) {
  cv::RNG rng(seed);
  cv::Mat sum = cv::Mat::zeros(size, size, CV_32F);
  for (double scale : {1.5, 3.0, 6.0, 12.0, 24.0, 48.0}) {
    cv::Mat n(size, size, CV_32F);
    rng.fill(n, cv::RNG::NORMAL, 0, 1);
    cv::GaussianBlur(n, n, cv::Size(0, 0), scale, scale, cv::BORDER_REFLECT);
    cv::Scalar m, s;
    cv::meanStdDev(n, m, s);
    sum += (n - m[0]) / s[0];
  }
  cv::Scalar m, s;
  cv::meanStdDev(sum, m, s);
  cv::Mat out = (sum - m[0]) * (contrast / s[0]) + mean;
  return out;
}

/// Frames of one scene at any focus step. Blur sigma (px) = sqrt(sigma0^2 + (k |F - F*|)^2).
class SyntheticFocus {
 public:
  SyntheticFocus(int best_step, double px_per_step, double noise_std, std::uint64_t seed,
                 int size = 192, double contrast = 35)
      : best_(best_step), k_(px_per_step), noise_(noise_std), rng_(seed) {
    clean_ = make_texture(size, seed * 7 + 1, 110, contrast);
    cv::dft(clean_, spectrum_, cv::DFT_COMPLEX_OUTPUT);
  }
  /// A flat field (no signal) with the same noise.
  static SyntheticFocus blank(double noise_std, std::uint64_t seed) {
    SyntheticFocus f(800, 0.3, noise_std, seed, 192, 0.0);
    return f;
  }
  int best_step() const { return best_; }
  double sigma_px(int step) const {
    const double d = k_ * std::abs(step - best_);
    return std::sqrt(1.0 + d * d);
  }
  /// Noise-free blurred image (CV_32F).
  cv::Mat blurred(int step) const {
    const double s = sigma_px(step);
    const int n = clean_.rows;
    cv::Mat spec = spectrum_.clone();
    for (int r = 0; r < n; ++r) {
      const double fy = (r <= n / 2 ? r : r - n) / static_cast<double>(n);
      auto* p = spec.ptr<cv::Vec2f>(r);
      for (int c = 0; c < n; ++c) {
        const double fx = (c <= n / 2 ? c : c - n) / static_cast<double>(n);
        const double h = std::exp(-2 * M_PI * M_PI * s * s * (fx * fx + fy * fy));
        p[c] *= static_cast<float>(h);
      }
    }
    cv::Mat out;
    cv::idft(spec, out, cv::DFT_REAL_OUTPUT | cv::DFT_SCALE);
    return out;
  }
  /// Noisy 8-bit frame and the true SNR (dB) of it.
  cv::Mat frame(int step, double* snr_db = nullptr, double extra_noise = 1.0) {
    cv::Mat b = blurred(step);
    cv::Mat noise(b.size(), CV_32F);
    rng_.fill(noise, cv::RNG::NORMAL, 0, noise_ * extra_noise);
    cv::Mat noisy = b + noise;
    cv::Mat out;
    noisy.convertTo(out, CV_8U);
    if (snr_db) {
      cv::Scalar m, s;
      cv::meanStdDev(b, m, s);
      *snr_db = 20 * std::log10(std::max(s[0], 1e-6) / (noise_ * extra_noise));
    }
    return out;
  }
  /// A probe for run_autofocus: search-mode frames get `search_noise_factor` more noise.
  control::FocusProbe probe(
      double search_noise_factor = 1.0,
      vision::SharpnessFunction f = vision::SharpnessFunction::normalized_variance) {
    return [this, search_noise_factor, f](int step, control::ScanMode mode) {
      double snr = 0;
      const cv::Mat im =
          frame(step, &snr, mode == control::ScanMode::search ? search_noise_factor : 1.0);
      ++frames_;
      return control::FocusSample{step, vision::sharpness(im, f), snr};
    };
  }
  int frames() const { return frames_; }

 private:
  int best_;
  double k_, noise_;
  cv::RNG rng_;
  cv::Mat clean_, spectrum_;
  int frames_ = 0;
};

}  // namespace semservo::test
