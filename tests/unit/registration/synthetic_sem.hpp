#pragma once
// Synthetic gold-on-carbon SEM frames with exact motion truth, for registration tests and
// benchmarks: grains with bright edges on a smooth background, a 1 px Gaussian beam, exact
// Fourier sub-pixel shifts, Lanczos rotation, brightness/contrast change and Gaussian noise at a
// chosen SNR (20 log10(std(clean) / std(noise))).
#include <cmath>
#include <cstdint>
#include <random>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace semservo::testing {

/// Renders a size x size sample (float, about 0.1..0.6) from a seed.
inline cv::Mat render_gold_on_carbon(int size, std::uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u01(0, 1);
  cv::Mat bg(8, 8, CV_32F);
  for (int y = 0; y < 8; ++y)
    for (int x = 0; x < 8; ++x) bg.at<float>(y, x) = static_cast<float>(0.08 + 0.05 * u01(rng));
  cv::Mat img;
  cv::resize(bg, img, cv::Size(size, size), 0, 0, cv::INTER_CUBIC);
  const int grains = size * size / 1500;
  for (int i = 0; i < grains; ++i) {
    const cv::Point2d c(u01(rng) * size, u01(rng) * size);
    const double a = 2 + 7 * u01(rng), b = a * (0.6 + 0.4 * u01(rng));
    const double ang = 180 * u01(rng);
    const double level = 0.33 * (0.85 + 0.3 * u01(rng));
    // Sub-pixel drawing (shift = 4 fractional bits) so positions are not quantised.
    const int s = 16;
    const cv::Point ci(static_cast<int>(c.x * s), static_cast<int>(c.y * s));
    const cv::Size ax(static_cast<int>(a * s), static_cast<int>(b * s));
    cv::ellipse(img, ci, ax, ang, 0, 360, cv::Scalar(level + 0.2), -1, cv::LINE_AA, 4);
    const cv::Size in(std::max(1, static_cast<int>((a - 1.2) * s)),
                      std::max(1, static_cast<int>((b - 1.2) * s)));
    cv::ellipse(img, ci, in, ang, 0, 360, cv::Scalar(level), -1, cv::LINE_AA, 4);
    if (u01(rng) < 0.5) {  // fine structure spot inside the grain
      cv::circle(img, ci, static_cast<int>(0.35 * b * s), cv::Scalar(level * 1.08), -1, cv::LINE_AA,
                 4);
    }
  }
  cv::GaussianBlur(img, img, cv::Size(0, 0), 1.0);  // beam
  return img;
}

/// Exact Fourier shift: out(x, y) = in(x - dx, y - dy) (periodic; crop the border afterwards).
inline cv::Mat fourier_shift(const cv::Mat& in, double dx, double dy) {
  cv::Mat spec;
  cv::dft(in, spec, cv::DFT_COMPLEX_OUTPUT);
  const int h = in.rows, w = in.cols;
  for (int y = 0; y < h; ++y) {
    const int v = y <= h / 2 ? y : y - h;
    for (int x = 0; x < w; ++x) {
      const int u = x <= w / 2 ? x : x - w;
      const double ph = -2 * M_PI * (u * dx / w + v * dy / h);
      cv::Vec2f& c = spec.at<cv::Vec2f>(y, x);
      const double re = c[0] * std::cos(ph) - c[1] * std::sin(ph);
      const double im = c[0] * std::sin(ph) + c[1] * std::cos(ph);
      c = cv::Vec2f(static_cast<float>(re), static_cast<float>(im));
    }
  }
  cv::Mat out;
  cv::idft(spec, out, cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  return out;
}

/// The central size x size crop.
inline cv::Mat crop_centre(const cv::Mat& in, int size) {
  return in(cv::Rect((in.cols - size) / 2, (in.rows - size) / 2, size, size)).clone();
}

/// Rotation by angle_deg (counter-clockwise on screen) about the centre of the crop plus a
/// translation (tx, ty): a crop pixel p lands at c + A (p - c) + t, as Artimagen's rotation set.
/// Returns the 2x3 truth matrix for the crop in `truth`.
inline cv::Mat rotate_translate_crop(const cv::Mat& render, int size, double angle_deg, double tx,
                                     double ty, cv::Matx23d* truth) {
  const double off = (render.cols - size) / 2.0;
  const cv::Point2d c_crop((size - 1) / 2.0, (size - 1) / 2.0);
  cv::Mat A = cv::getRotationMatrix2D(c_crop, angle_deg, 1.0);
  A.at<double>(0, 2) += tx;
  A.at<double>(1, 2) += ty;
  if (truth) *truth = cv::Matx23d(A);
  // In render coordinates: q = p + off; q' = A(q - off) + off.
  cv::Mat Ar = A.clone();
  const double a00 = A.at<double>(0, 0), a01 = A.at<double>(0, 1), a10 = A.at<double>(1, 0),
               a11 = A.at<double>(1, 1);
  Ar.at<double>(0, 2) = A.at<double>(0, 2) + off - (a00 * off + a01 * off);
  Ar.at<double>(1, 2) = A.at<double>(1, 2) + off - (a10 * off + a11 * off);
  cv::Mat moved;
  cv::warpAffine(render, moved, Ar, render.size(), cv::INTER_LANCZOS4, cv::BORDER_REFLECT);
  return crop_centre(moved, size);
}

/// Brightness b and contrast g about mean mu (I' = mu b + g (I - mu)), Gaussian noise for
/// snr_db measured against std(clean), quantised to 8 bits.
inline cv::Mat degrade(const cv::Mat& clean, double snr_db, double brightness, double contrast,
                       std::mt19937& rng) {
  cv::Scalar mean, sd;
  cv::meanStdDev(clean, mean, sd);
  cv::Mat bc = (clean - mean[0]) * contrast + mean[0] * brightness;
  cv::Mat noise(clean.size(), CV_32F);
  const double sigma = sd[0] * contrast / std::pow(10.0, snr_db / 20.0);
  std::normal_distribution<float> n(0.f, static_cast<float>(sigma));
  for (int y = 0; y < noise.rows; ++y)
    for (int x = 0; x < noise.cols; ++x) noise.at<float>(y, x) = n(rng);
  cv::Mat out;
  cv::Mat(bc + noise).convertTo(out, CV_8U, 255.0);
  return out;
}

/// A drift sequence: frames[0] is the reference; frame k is shifted by truth[k] (px).
struct DriftSequence {
  std::vector<cv::Mat> frames;
  std::vector<cv::Point2d> truth;
};

/// n frames of size px, random sub-pixel shifts within +-max_shift_px, SNR uniform in
/// [snr_lo, snr_hi] dB, brightness and contrast each varying by up to +-15%.
inline DriftSequence make_drift_sequence(int size, int n, double max_shift_px, double snr_lo,
                                         double snr_hi, std::uint32_t seed) {
  const int margin = 32 + static_cast<int>(std::ceil(max_shift_px));
  const cv::Mat render = render_gold_on_carbon(size + 2 * margin, seed);
  std::mt19937 rng(seed + 1);
  std::uniform_real_distribution<double> u(-1, 1), snr(snr_lo, snr_hi);
  DriftSequence s;
  for (int k = 0; k < n; ++k) {
    const cv::Point2d d =
        k == 0 ? cv::Point2d(0, 0) : cv::Point2d(max_shift_px * u(rng), max_shift_px * u(rng));
    const cv::Mat moved = (d.x == 0 && d.y == 0) ? render : fourier_shift(render, d.x, d.y);
    s.frames.push_back(
        degrade(crop_centre(moved, size), snr(rng), 1 + 0.15 * u(rng), 1 + 0.15 * u(rng), rng));
    s.truth.push_back(d);
  }
  return s;
}

}  // namespace semservo::testing
