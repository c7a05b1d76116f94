// Two-frame SNR (Frank and Al-Ali 1975) after phase-correlation registration and an all-pass
// Fourier shift.
#include "semservo/vision/snr_pair.hpp"

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstdio>
#include <stdexcept>
#include <string>
#include <vector>

#include "semservo/vision/snr.hpp"

namespace semservo::vision {
namespace {

constexpr int kMinSidePx = 32;

std::string size_of(const cv::Mat& m) {
  return std::to_string(m.cols) + "x" + std::to_string(m.rows);
}

std::string type_of(const cv::Mat& m) {
  if (m.channels() != 1) return std::to_string(m.channels()) + "-channel";
  if (m.depth() == CV_8U) return "8-bit";
  if (m.depth() == CV_16U) return "16-bit";
  return "non-integer";
}

void check_pair(const cv::Mat& a, const cv::Mat& b) {
  if (a.empty() || b.empty()) {
    throw std::invalid_argument(std::string("two-frame SNR: ") + (a.empty() ? "A" : "B") +
                                " is an empty image");
  }
  for (const cv::Mat* m : {&a, &b}) {
    if (m->channels() != 1 || (m->depth() != CV_8U && m->depth() != CV_16U)) {
      throw std::invalid_argument(std::string("two-frame SNR: ") + (m == &a ? "A" : "B") +
                                  " is a " + type_of(*m) +
                                  " image (only single-channel 8- or 16-bit)");
    }
  }
  if (a.depth() != b.depth()) {
    throw std::invalid_argument("two-frame SNR: A is " + type_of(a) + ", B is " + type_of(b) +
                                " (both frames must have the same bit depth)");
  }
  if (a.size() != b.size()) {
    throw std::invalid_argument("two-frame SNR: A is " + size_of(a) + " px, B is " + size_of(b) +
                                " px (the frames must have the same size)");
  }
  if (a.cols < kMinSidePx || a.rows < kMinSidePx) {
    throw std::invalid_argument("two-frame SNR: frames of " + size_of(a) +
                                " px are too small (at least " + std::to_string(kMinSidePx) + "x" +
                                std::to_string(kMinSidePx) + ")");
  }
}

/// exp(2 pi i u f / n) for the DFT bins u = 0 .. n-1 (negative frequencies above n/2). The
/// Nyquist bin of an even n gets the real part only, so the spectrum stays Hermitian and the
/// shifted image real.
std::vector<std::complex<double>> phase_ramp(int n, double f) {
  std::vector<std::complex<double>> r(n);
  for (int k = 0; k < n; ++k) {
    const int u = k <= n / 2 ? k : k - n;
    r[k] = std::polar(1.0, 2 * M_PI * u * f / n);
  }
  if (n % 2 == 0) r[n / 2] = std::cos(M_PI * f);
  return r;
}

/// "(dx, dy)" to 0.01 px, for messages.
std::string shift_text(double dx, double dy) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "(%.2f, %.2f)", dx, dy);
  return buf;
}

SnrPairEstimate refuse(SnrPairEstimate e, std::string reason) {
  SnrPairEstimate r;
  r.dx_px = e.dx_px;
  r.dy_px = e.dy_px;
  r.confidence = e.confidence;
  r.reason = std::move(reason);
  return r;
}

/// Correlation statistics of two equal-size CV_64F regions, centred (two passes).
struct PairMoments {
  double var_a = 0, var_b = 0, cov = 0, var_diff = 0;
};

PairMoments moments(const cv::Mat& a, const cv::Mat& b) {
  const double ma = cv::mean(a)[0], mb = cv::mean(b)[0];
  PairMoments m;
  for (int y = 0; y < a.rows; ++y) {
    const double* pa = a.ptr<double>(y);
    const double* pb = b.ptr<double>(y);
    for (int x = 0; x < a.cols; ++x) {
      const double da = pa[x] - ma, db = pb[x] - mb;
      m.var_a += da * da;
      m.var_b += db * db;
      m.cov += da * db;
      m.var_diff += (da - db) * (da - db);
    }
  }
  const double n = double(a.total());
  m.var_a /= n;
  m.var_b /= n;
  m.cov /= n;
  m.var_diff /= n;
  return m;
}

}  // namespace

cv::Mat fractional_shift(const cv::Mat& in, double fx, double fy) {
  if (in.empty() || in.channels() != 1) {
    throw std::invalid_argument("fractional_shift: needs a non-empty single-channel image");
  }
  if (!(std::abs(fx) <= 0.5 + 1e-9 && std::abs(fy) <= 0.5 + 1e-9)) {
    throw std::invalid_argument("fractional_shift: shift " + shift_text(fx, fy) +
                                " px is not within +-0.5 px");
  }
  cv::Mat d, mirrored, spectrum, shifted;
  in.convertTo(d, CV_64F);
  if (fx == 0 && fy == 0) return d;
  // abc -> abccba: the periodic extension of the mirrored frame has no jump at the borders, so
  // the shift rings only where the image has structure.
  cv::copyMakeBorder(d, mirrored, 0, d.rows, 0, d.cols, cv::BORDER_REFLECT);
  cv::dft(mirrored, spectrum, cv::DFT_COMPLEX_OUTPUT);
  const auto rx = phase_ramp(spectrum.cols, fx);
  const auto ry = phase_ramp(spectrum.rows, fy);
  for (int y = 0; y < spectrum.rows; ++y) {
    auto* row = spectrum.ptr<std::complex<double>>(y);
    for (int x = 0; x < spectrum.cols; ++x) row[x] *= ry[y] * rx[x];
  }
  cv::idft(spectrum, shifted, cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  return shifted(cv::Rect(0, 0, d.cols, d.rows)).clone();
}

SnrPairEstimate snr_of_shifted_pair(const cv::Mat& a, const cv::Mat& b, cv::Point2d shift_px,
                                    const SnrPairOptions& options) {
  check_pair(a, b);
  if (options.margin_px < 0) {
    throw std::invalid_argument("two-frame SNR: margin_px " + std::to_string(options.margin_px) +
                                " is negative");
  }
  SnrPairEstimate e;
  e.dx_px = shift_px.x;
  e.dy_px = shift_px.y;
  // B'(x) = B(x + d) = Bf(x + n), n the whole pixels of d, Bf = B moved by the fraction.
  const int nx = int(std::lround(shift_px.x)), ny = int(std::lround(shift_px.y));
  const int m = options.margin_px;
  const cv::Rect overlap(std::max(0, -nx) + m, std::max(0, -ny) + m, a.cols - std::abs(nx) - 2 * m,
                         a.rows - std::abs(ny) - 2 * m);
  const double fraction =
      overlap.width > 0 && overlap.height > 0 ? double(overlap.area()) / double(a.total()) : 0.0;
  if (fraction < options.min_overlap_fraction || overlap.width < 8 || overlap.height < 8) {
    return refuse(e, "the frames overlap too little: a shift of " +
                         shift_text(shift_px.x, shift_px.y) + " px leaves " +
                         std::to_string(int(std::round(100 * fraction))) +
                         " % of the frame, at least " +
                         std::to_string(int(std::round(100 * options.min_overlap_fraction))) +
                         " % is needed");
  }
  const cv::Mat bf = fractional_shift(b, shift_px.x - nx, shift_px.y - ny);
  cv::Mat ad;
  a(overlap).convertTo(ad, CV_64F);
  const PairMoments mo = moments(ad, bf(overlap + cv::Point(nx, ny)));

  e.overlap = overlap;
  e.overlap_fraction = fraction;
  e.rho = mo.var_a > 0 && mo.var_b > 0 ? mo.cov / std::sqrt(mo.var_a * mo.var_b) : 0.0;
  e.noise_std = std::sqrt(mo.var_diff / 2);
  e.signal_std = std::sqrt(std::max(mo.cov, 0.0));
  if (e.rho <= 0) {
    e.snr_db = kSnrFloorDb;
  } else if (e.rho >= 1) {
    e.snr_db = kSnrCapDb;
  } else {
    e.snr_db = std::clamp(10 * std::log10(e.rho / (1 - e.rho)), kSnrFloorDb, kSnrCapDb);
  }
  e.ok = true;
  return e;
}

SnrPairEstimate estimate_snr_pair(const cv::Mat& a, const cv::Mat& b,
                                  const SnrPairOptions& options) {
  check_pair(a, b);
  RegistrationOptions ro;
  ro.method = RegistrationMethod::Phase;
  ro.phase = options.phase;
  ro.rotation_guard = options.rotation_guard;
  ro.rotation_guard.use_log_polar = false;  // a translation or nothing
  Registration r = register_images(a, b, ro);
  if (!r.ok && options.fallback_whitening_alpha >= 0 &&
      options.fallback_whitening_alpha != ro.phase.whitening_alpha) {
    ro.phase.whitening_alpha = options.fallback_whitening_alpha;
    r = register_images(a, b, ro);
  }
  SnrPairEstimate e;
  e.confidence = r.confidence;
  if (!r.ok) return refuse(e, "B does not register onto A (" + r.reason + ")");
  e = snr_of_shifted_pair(a, b, {r.dx_px, r.dy_px}, options);
  e.confidence = r.confidence;
  return e;
}

}  // namespace semservo::vision
