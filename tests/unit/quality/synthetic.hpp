#pragma once
/// Synthetic SEM-like test images with a known signal and known noise, for the quality tests.
#include <cmath>
#include <cstdint>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace semservo::test {

/// Noise-free gold-on-carbon-like scene as floats in grey levels: a smooth background with
/// bright disc-shaped grains with brighter rims, blurred by a Gaussian beam of `beam_sigma_px`.
inline cv::Mat1f grain_scene(int width, int height, double beam_sigma_px, std::uint64_t seed,
                             double grain_min_px = 3, double grain_max_px = 9) {
  cv::RNG rng(seed);
  cv::Mat1f img(height, width);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      img(y, x) = float(55 + 12 * std::sin(x * 0.013 + 0.4) * std::cos(y * 0.011 - 0.3));
    }
  }
  const int grains = width * height / 700;
  for (int i = 0; i < grains; ++i) {
    const cv::Point c(rng.uniform(0, width), rng.uniform(0, height));
    const int r = int(rng.uniform(grain_min_px, grain_max_px));
    const float level = float(rng.uniform(100.0, 130.0));
    cv::circle(img, c, r, cv::Scalar(level), cv::FILLED, cv::LINE_8);
    cv::circle(img, c, r, cv::Scalar(level + 40), 1, cv::LINE_8);
  }
  if (beam_sigma_px > 0) cv::GaussianBlur(img, img, cv::Size(), beam_sigma_px);
  return img;
}

/// Standard deviation of a float image.
inline double std_of(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0];
}

/// `clean` plus white Gaussian noise of `sigma` grey levels, converted to 8 or 16 bit
/// (rounded, saturated). 16-bit images are scaled by `scale16` first.
inline cv::Mat add_noise(const cv::Mat1f& clean, double sigma, std::uint64_t seed, int depth,
                         double scale16 = 257.0) {
  cv::RNG rng(seed);
  cv::Mat1f noise(clean.size());
  rng.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  cv::Mat1f noisy = clean + noise;
  cv::Mat out;
  if (depth == CV_8U) {
    noisy.convertTo(out, CV_8U);
  } else {
    noisy.convertTo(out, CV_16U, scale16);
  }
  return out;
}

}  // namespace semservo::test
