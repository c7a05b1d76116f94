#pragma once
// Synthetic SEM frames of a micro-handling scene with exact truth: square silicon parts (bright,
// with edge-effect rims) on a textured substrate, the gripper's two fingers entering from one
// side, each layer with its own defocus blur, Gaussian noise at a chosen SNR, 8-bit output.
#include <algorithm>
#include <cmath>
#include <optional>
#include <random>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace semservo_test {

struct SynthPart {
  cv::Point2d centre_px;
  double side_px = 14;
  double angle_deg = 0;  ///< positive turns x towards y (image axes, y down)
};

struct SynthFingers {
  cv::Point2d tip_px;     ///< centre between the inner tip corners
  double axis_deg = -90;  ///< direction the fingers point (image axes); -90 = up the screen
  double gap_px = 40;     ///< inner edge to inner edge
  double width_px = 60;   ///< each finger
  bool left = true, right = true;
  double blur_sigma_px = 6;  ///< out of focus when the parts are in focus
  /// Inner corners: left is on the left looking along the axis on screen (y down).
  cv::Point2d left_tip() const {
    const cv::Point2d n = normal();
    return tip_px + 0.5 * gap_px * n;
  }
  cv::Point2d right_tip() const { return tip_px - 0.5 * gap_px * normal(); }
  cv::Point2d axis() const {
    const double a = axis_deg * CV_PI / 180;
    return {std::cos(a), std::sin(a)};
  }
  cv::Point2d normal() const {
    const cv::Point2d a = axis();
    return {a.y, -a.x};
  }
};

struct SynthScene {
  cv::Size size{512, 512};
  std::vector<SynthPart> parts;
  std::optional<SynthFingers> fingers;
  double substrate = 0.40, part_level = 0.55, finger_level = 0.62;
  double rim_gain = 1.2, rim_px = 1.0;
  double texture_amp = 0.03, texture_sigma_px = 3;
  double part_blur_sigma_px = 1.0;
  double snr_db = 5;  ///< std(clean) / std(noise)
  unsigned seed = 1;
  double measured_snr_db = 0;  ///< of the last render
};

namespace detail {

/// Coverage-weighted yield of one square (4 x 4 samples a pixel) added over `img`.
inline void draw_part(cv::Mat& img, const SynthPart& p, double level, double rim_gain,
                      double rim_px) {
  const double ca = std::cos(p.angle_deg * CV_PI / 180), sa = std::sin(p.angle_deg * CV_PI / 180);
  const double h = 0.5 * p.side_px, ext = h * 1.5 + 2;
  const int c0 = std::max(0, static_cast<int>(p.centre_px.x - ext));
  const int c1 = std::min(img.cols - 1, static_cast<int>(p.centre_px.x + ext));
  const int r0 = std::max(0, static_cast<int>(p.centre_px.y - ext));
  const int r1 = std::min(img.rows - 1, static_cast<int>(p.centre_px.y + ext));
  for (int r = r0; r <= r1; ++r)
    for (int c = c0; c <= c1; ++c) {
      double cov = 0, y = 0;
      for (int j = 0; j < 4; ++j)
        for (int i = 0; i < 4; ++i) {
          const double x = c - 0.375 + 0.25 * i - p.centre_px.x;
          const double yy = r - 0.375 + 0.25 * j - p.centre_px.y;
          const double lx = ca * x + sa * yy, ly = -sa * x + ca * yy;
          const double d = std::min(h - std::abs(lx), h - std::abs(ly));
          if (d < 0) continue;
          cov += 1.0 / 16;
          y += level * (1 + rim_gain * std::exp(-d / rim_px)) / 16;
        }
      float& v = img.at<float>(r, c);
      v = static_cast<float>(v * (1 - cov) + y);
    }
}

/// Coverage (4 x 4 samples) of the two fingers, in [0, 1].
inline cv::Mat finger_coverage(cv::Size size, const SynthFingers& f) {
  cv::Mat cov(size, CV_32F, cv::Scalar(0));
  const cv::Point2d a = f.axis(), n = f.normal();
  for (int r = 0; r < size.height; ++r)
    for (int c = 0; c < size.width; ++c) {
      double k = 0;
      for (int j = 0; j < 4; ++j)
        for (int i = 0; i < 4; ++i) {
          const cv::Point2d d(c - 0.375 + 0.25 * i - f.tip_px.x, r - 0.375 + 0.25 * j - f.tip_px.y);
          const double u = d.dot(a), v = d.dot(n);
          if (u > 0) continue;
          const bool in_left = f.left && v >= 0.5 * f.gap_px && v <= 0.5 * f.gap_px + f.width_px;
          const bool in_right =
              f.right && v <= -0.5 * f.gap_px && v >= -0.5 * f.gap_px - f.width_px;
          if (in_left || in_right) k += 1.0 / 16;
        }
      cov.at<float>(r, c) = static_cast<float>(k);
    }
  return cov;
}

}  // namespace detail

/// Renders the scene: 8-bit (0..1 maps to 0..255), as the simulated SEM delivers it.
inline cv::Mat render(SynthScene& s) {
  cv::setRNGSeed(static_cast<int>(s.seed));
  cv::Mat tex(s.size, CV_32F);
  cv::randn(tex, 0, 1);
  cv::GaussianBlur(tex, tex, cv::Size(), s.texture_sigma_px);
  cv::Scalar m, sd;
  cv::meanStdDev(tex, m, sd);
  cv::Mat spec = s.substrate + tex * (s.texture_amp / std::max(sd[0], 1e-9));
  for (const SynthPart& p : s.parts) detail::draw_part(spec, p, s.part_level, s.rim_gain, s.rim_px);
  if (s.part_blur_sigma_px > 0)
    cv::GaussianBlur(spec, spec, cv::Size(), s.part_blur_sigma_px, s.part_blur_sigma_px,
                     cv::BORDER_REFLECT);
  cv::Mat clean = spec;
  if (s.fingers) {
    cv::Mat cov = detail::finger_coverage(s.size, *s.fingers);
    cv::Mat ftex(s.size, CV_32F);
    cv::randn(ftex, 0, 1);
    cv::GaussianBlur(ftex, ftex, cv::Size(), 4);
    cv::meanStdDev(ftex, m, sd);
    cv::Mat fy = cov.mul(s.finger_level + ftex * (0.03 / std::max(sd[0], 1e-9)));
    if (s.fingers->blur_sigma_px > 0) {
      cv::GaussianBlur(cov, cov, cv::Size(), s.fingers->blur_sigma_px, 0, cv::BORDER_REPLICATE);
      cv::GaussianBlur(fy, fy, cv::Size(), s.fingers->blur_sigma_px, 0, cv::BORDER_REPLICATE);
    }
    clean = spec.mul(1.0 - cov) + fy;
  }
  cv::meanStdDev(clean, m, sd);
  const double noise_sd = sd[0] / std::pow(10.0, s.snr_db / 20);
  cv::Mat noise(s.size, CV_32F);
  cv::randn(noise, 0, noise_sd);
  cv::Mat out;
  cv::Mat(clean + noise).convertTo(out, CV_8U, 255.0);
  cv::Mat back;
  out.convertTo(back, CV_32F, 1 / 255.0);
  cv::meanStdDev(back - clean, m, sd);
  cv::Scalar m2, sd2;
  cv::meanStdDev(clean, m2, sd2);
  s.measured_snr_db = 20 * std::log10(sd2[0] / sd[0]);
  return out;
}

/// Random parts of side `side_px`, at least `spacing` sides apart, inside `area`, rotated
/// uniformly within +-max_deg.
inline std::vector<SynthPart> scatter_parts(int n, double side_px, double max_deg, cv::Rect area,
                                            unsigned seed, double spacing = 3) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> ux(area.x, area.x + area.width),
      uy(area.y, area.y + area.height), ua(-max_deg, max_deg);
  std::vector<SynthPart> out;
  for (int tries = 0; static_cast<int>(out.size()) < n && tries < 1000; ++tries) {
    SynthPart p{{ux(rng), uy(rng)}, side_px, ua(rng)};
    const bool clear = std::all_of(out.begin(), out.end(), [&](const SynthPart& q) {
      return cv::norm(q.centre_px - p.centre_px) > spacing * side_px;
    });
    if (clear) out.push_back(p);
  }
  return out;
}

}  // namespace semservo_test
