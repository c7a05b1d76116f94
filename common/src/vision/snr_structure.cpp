// The default SNR estimator: white noise plus line-correlated noise (row offset and gain),
// scan-line jitter and noise correlated along the scan, from one frame. See snr.hpp.
#include <algorithm>
#include <array>
#include <cmath>
#include <string_view>
#include <vector>

#include <opencv2/core/hal/intrin.hpp>

#include "snr_internal.hpp"

namespace semservo::vision::detail {
namespace {

constexpr int kTaps = 7;  // the 6th-order difference and its companions across lines
constexpr std::array<float, kTaps> kDiff6{1, -6, 15, -20, 15, -6, 1};
// Quadratic Savitzky-Golay smoother over 7 lines (weights / 21): a quadratic in the line
// offset, so the 6th difference is orthogonal to it (sum of products 0) and the smoothed
// line's noise is uncorrelated with the difference's; it keeps the signal's curvature across
// lines, which a box mean would blur into the regressors (jitter read 0.06 px high with one).
constexpr std::array<float, kTaps> kSavGol7{-2.f / 21, 3.f / 21, 6.f / 21, 7.f / 21,
                                            6.f / 21,  3.f / 21, -2.f / 21};
constexpr double kSavGol7Gain = 1.0 / 3.0;  // its white-noise gain: sum of squared weights
// Least-squares slope across the 7 lines (linear in the offset: also orthogonal to the 6th
// difference, so for Gaussian noise its noise is independent of the difference's).
constexpr std::array<float, kTaps> kSlope7{-3.f / 28, -2.f / 28, -1.f / 28, 0.f,
                                           1.f / 28,  2.f / 28,  3.f / 28};
constexpr int kMaxLag = 6;
// Autocorrelation of the 6th difference at lags 0..6: its white-noise gain for noise of
// correlation rho(t) along the filter is a(0) + 2 sum a(t) rho(t).
constexpr std::array<double, kMaxLag + 1> kDiff6Acf{924, -792, 495, -220, 66, -12, 1};
// The D6y-filtered row terms of neighbouring rows are correlated (the filter's
// autocorrelation): their sample variance spreads as if there were 1 + 2 sum (a(t)/a(0))^2
// = 3.17 times fewer rows.
constexpr double kDiff6VarianceInflation = 3.17;
constexpr double kSignificanceSigmas = 3.0;  // row terms below this are reported as 0
constexpr int kMinStructureRows = 24, kMinStructureCols = 24;
constexpr int kRegressors = 4;     // 1, s - mean(s), s', s''
constexpr int kSegmentPx = 32;     // row segments for the noise's correlation along x
constexpr int kSegmentPairs = 24;  // lag products per segment and lag (<= 32 - kMaxLag)
constexpr double kCorrelationFloor = 0.04;
using Vec = cv::v_float32x4;  // OpenCV's portable 128-bit SIMD (scalar where there is none)
constexpr int kLanes = Vec::nlanes;

/// The 6th difference across lines (r), the smoothed lines (s) and the signal's slope across
/// lines (dy), for lines 3..H-4.
struct AcrossLines {
  cv::Mat1f r, s, dy;
};

AcrossLines across_lines(const cv::Mat1f& f) {
  const int rows = f.rows - kTaps + 1;
  AcrossLines a{cv::Mat1f(rows, f.cols), cv::Mat1f(rows, f.cols), cv::Mat1f(rows, f.cols)};
  for (int i = 0; i < rows; ++i) {
    const float* p[kTaps];
    for (int k = 0; k < kTaps; ++k) p[k] = f.ptr<float>(i + k);
    float* r = a.r.ptr<float>(i);
    float* s = a.s.ptr<float>(i);
    float* d = a.dy.ptr<float>(i);
    int x = 0;
    for (; x + kLanes <= f.cols; x += kLanes) {
      Vec vr = cv::v_setzero_f32(), vs = vr, vd = vr;
      for (int k = 0; k < kTaps; ++k) {
        const Vec v = cv::v_load(p[k] + x);
        vr = cv::v_fma(v, cv::v_setall_f32(kDiff6[k]), vr);
        vs = cv::v_fma(v, cv::v_setall_f32(kSavGol7[k]), vs);
        vd = cv::v_fma(v, cv::v_setall_f32(kSlope7[k]), vd);
      }
      cv::v_store(r + x, vr);
      cv::v_store(s + x, vs);
      cv::v_store(d + x, vd);
    }
    for (; x < f.cols; ++x) {
      r[x] = s[x] = d[x] = 0;
      for (int k = 0; k < kTaps; ++k) {
        r[x] += kDiff6[k] * p[k][x];
        s[x] += kSavGol7[k] * p[k][x];
        d[x] += kSlope7[k] * p[k][x];
      }
    }
  }
  return a;
}

/// sum_x a[x] * b[x], SIMD partial sums.
float dot(const float* a, const float* b, int n) {
  Vec acc = cv::v_setzero_f32();
  int x = 0;
  for (; x + kLanes <= n; x += kLanes) acc = cv::v_fma(cv::v_load(a + x), cv::v_load(b + x), acc);
  float s = cv::v_reduce_sum(acc);
  for (; x < n; ++x) s += a[x] * b[x];
  return s;
}

/// Solves the 4x4 normal equations (Cholesky) and returns the inverse's diagonal too.
bool solve4(const std::array<double, 16>& xtx, const std::array<double, 4>& xty,
            std::array<double, 4>& coef, std::array<double, 4>& inv_diag) {
  double l[4][4] = {};
  for (int j = 0; j < 4; ++j) {
    double d = xtx[j * 4 + j];
    for (int k = 0; k < j; ++k) d -= l[j][k] * l[j][k];
    if (!(d > 1e-9 * (xtx[j * 4 + j] + 1e-30))) return false;  // a flat row: no regression
    l[j][j] = std::sqrt(d);
    for (int i = j + 1; i < 4; ++i) {
      double v = xtx[i * 4 + j];
      for (int k = 0; k < j; ++k) v -= l[i][k] * l[j][k];
      l[i][j] = v / l[j][j];
    }
  }
  double z[4];
  for (int i = 0; i < 4; ++i) {
    double v = xty[i];
    for (int k = 0; k < i; ++k) v -= l[i][k] * z[k];
    z[i] = v / l[i][i];
  }
  for (int i = 3; i >= 0; --i) {
    double v = z[i];
    for (int k = i + 1; k < 4; ++k) v -= l[k][i] * coef[k];
    coef[i] = v / l[i][i];
  }
  double li[4][4] = {};  // L^-1, lower triangular
  for (int j = 0; j < 4; ++j) {
    li[j][j] = 1.0 / l[j][j];
    for (int i = j + 1; i < 4; ++i) {
      double v = 0;
      for (int k = j; k < i; ++k) v -= l[i][k] * li[k][j];
      li[i][j] = v / l[i][i];
    }
  }
  for (int j = 0; j < 4; ++j) {
    inv_diag[j] = 0;
    for (int k = j; k < 4; ++k) inv_diag[j] += li[k][j] * li[k][j];
  }
  return true;
}

/// The per-row regression of r on {1, s - mean s, s', s''}, pooled over rows.
struct RowTerms {
  std::vector<double> offset, gain, shift;  // coefficients per row (of 1, s - mean s, s')
  double offset_sampling = 0, gain_sampling = 0, shift_sampling = 0;  // their sampling var
  double signal_row_var = 0;                                          // mean over rows of var_x(s)
  double slope_var = 0;     // mean over rows of mean_x(s'^2)
  double residual_var = 0;  // of the regression's residual, per pixel
  cv::Mat1f residual;       // per row, x = 1..W-2
};

/// Normal equations of one row: X^T X (4x4) and X^T r from the regressors u1..u3 (the sums
/// of u2 = s' and u3 = s'' telescope, but are summed like the rest for simplicity).
void normal_equations(const float* u1, const float* u2, const float* u3, const float* r, int n,
                      std::array<double, 16>& a, std::array<double, 4>& b) {
  constexpr int kSums = 12;
  Vec acc[kSums];
  for (auto& v : acc) v = cv::v_setzero_f32();
  int x = 0;
  for (; x + kLanes <= n; x += kLanes) {
    const Vec p = cv::v_load(u1 + x), q = cv::v_load(u2 + x), v = cv::v_load(u3 + x),
              y = cv::v_load(r + x);
    acc[0] += q;
    acc[1] += v;
    acc[2] = cv::v_fma(p, p, acc[2]);
    acc[3] = cv::v_fma(p, q, acc[3]);
    acc[4] = cv::v_fma(p, v, acc[4]);
    acc[5] = cv::v_fma(q, q, acc[5]);
    acc[6] = cv::v_fma(q, v, acc[6]);
    acc[7] = cv::v_fma(v, v, acc[7]);
    acc[8] += y;
    acc[9] = cv::v_fma(p, y, acc[9]);
    acc[10] = cv::v_fma(q, y, acc[10]);
    acc[11] = cv::v_fma(v, y, acc[11]);
  }
  double s[kSums];
  for (int k = 0; k < kSums; ++k) s[k] = cv::v_reduce_sum(acc[k]);
  for (; x < n; ++x) {
    const double p = u1[x], q = u2[x], v = u3[x], y = r[x];
    const double terms[kSums] = {q,     v,     p * p, p * q, p * v, q * q,
                                 q * v, v * v, y,     p * y, q * y, v * y};
    for (int k = 0; k < kSums; ++k) s[k] += terms[k];
  }
  a = {double(n), 0,    s[0], s[1], 0,    s[2], s[3], s[4],
       s[0],      s[3], s[5], s[6], s[1], s[4], s[6], s[7]};
  b = {s[8], s[9], s[10], s[11]};
}

// One row: regressors, coefficients and their sampling variances, residual.
void regress_row(const float* r, const float* s, int w, std::vector<float>& buf, float* e,
                 RowTerms& t) {
  const int n = w - 2;  // x = 1..w-2 (s' and s'' need both neighbours)
  float* u1 = buf.data();
  float* u2 = u1 + n;
  float* u3 = u2 + n;
  float sum = 0;
  for (int x = 1; x <= n; ++x) sum += s[x];
  const float mean = sum / float(n);
  for (int x = 1; x <= n; ++x) {
    u1[x - 1] = s[x] - mean;
    u2[x - 1] = 0.5f * (s[x + 1] - s[x - 1]);
    u3[x - 1] = s[x + 1] + s[x - 1] - 2.f * s[x];
  }
  std::array<double, 16> a{};
  std::array<double, 4> b{};
  normal_equations(u1, u2, u3, r + 1, n, a, b);
  std::array<double, 4> c{}, inv{};
  if (!solve4(a, b, c, inv)) c = {b[0] / n, 0, 0, 0}, inv = {1.0 / n, 0, 0, 0};
  const float c0 = float(c[0]), c1 = float(c[1]), c2 = float(c[2]), c3 = float(c[3]);
  for (int x = 0; x < n; ++x) e[x] = r[x + 1] - c0 - c1 * u1[x] - c2 * u2[x] - c3 * u3[x];
  const double rss = dot(e, e, n);
  const double sigma2 = rss / std::max(1, n - kRegressors);
  t.residual_var += rss;
  t.offset.push_back(c[0]);
  t.gain.push_back(c[1]);
  t.shift.push_back(c[2]);
  t.offset_sampling += sigma2 * inv[0];
  t.gain_sampling += sigma2 * inv[1];
  t.shift_sampling += sigma2 * inv[2];
  t.signal_row_var += a[5] / n;
  t.slope_var += a[10] / n;
}

RowTerms row_terms(const AcrossLines& al) {
  RowTerms t;
  const int w = al.r.cols;
  t.residual.create(al.r.rows, w - 2);
  std::vector<float> buf(3 * std::size_t(w));
  for (int i = 0; i < al.r.rows; ++i)
    regress_row(al.r.ptr<float>(i), al.s.ptr<float>(i), w, buf, t.residual.ptr<float>(i), t);
  const double rows = double(al.r.rows);
  t.offset_sampling /= rows;
  t.gain_sampling /= rows;
  t.shift_sampling /= rows;
  t.signal_row_var /= rows;
  t.slope_var /= rows;
  t.residual_var /= double(t.residual.total());
  return t;
}

/// Correlation of the noise along x at lags 0..6 from the residual's row segments. The signal
/// that leaks through the difference across lines (at edges running along x) is smooth along
/// x and would read as correlated noise (0.14 at 30 dB on a sharp synthetic scene); it sits
/// where the signal changes across lines, so only the half of the segments where the signal's
/// slope across lines (dy) is lower is pooled (that leaves ~0.03). The slope's noise is
/// independent of the residual's, so the selection does not bias the noise's correlation
/// (selecting on the residual's own variance read AR(1) 0.2 as 0.15).
std::array<double, kMaxLag + 1> along_line_correlation(const cv::Mat1f& e, const cv::Mat1f& dy) {
  std::array<double, kMaxLag + 1> rho{1, 0, 0, 0, 0, 0, 0};
  const int per_row = e.cols / kSegmentPx;
  std::vector<float> slope(std::size_t(per_row) * e.rows);
  for (int i = 0; i < e.rows; ++i) {
    const float* d = dy.ptr<float>(i) + 1;  // e's x = 0 is dy's x = 1
    for (int k = 0; k < per_row; ++k)
      slope[std::size_t(i) * per_row + k] = dot(d + k * kSegmentPx, d + k * kSegmentPx, kSegmentPx);
  }
  if (slope.empty()) return rho;
  std::vector<float> sorted = slope;
  auto mid = sorted.begin() + sorted.size() / 2;
  std::nth_element(sorted.begin(), mid, sorted.end());
  const float threshold = *mid;
  std::array<double, kMaxLag + 1> sum{};
  for (int i = 0; i < e.rows; ++i) {
    const float* p = e.ptr<float>(i);
    for (int k = 0; k < per_row; ++k) {
      if (slope[std::size_t(i) * per_row + k] > threshold) continue;
      const float* q = p + k * kSegmentPx;
      for (int lag = 0; lag <= kMaxLag; ++lag) sum[lag] += dot(q, q + lag, kSegmentPairs);
    }
  }
  if (!(sum[0] > 0)) return rho;
  for (int lag = 1; lag <= kMaxLag; ++lag) rho[lag] = std::clamp(sum[lag] / sum[0], -1.0, 1.0);
  return rho;
}

/// The correlation the white-noise gain is corrected for. What leaks past the segment
/// selection reads as a correlation of up to ~0.03 on sharp frames at 25-30 dB; below
/// kCorrelationFloor the correction is faded out (fully applied from twice that), so white
/// noise keeps its accuracy.
std::array<double, kMaxLag + 1> correction_correlation(std::array<double, kMaxLag + 1> rho) {
  const double weight =
      std::clamp((std::abs(rho[1]) - kCorrelationFloor) / kCorrelationFloor, 0.0, 1.0);
  for (int lag = 1; lag <= kMaxLag; ++lag) rho[lag] *= weight;
  return rho;
}

// Mean square of the 6th difference along x of r (the separable 2-D difference), per pixel.
double diff6_x_mean_square(const cv::Mat1f& r) {
  double sum = 0;
  const int n = r.cols - kTaps + 1;
  for (int i = 0; i < r.rows; ++i) {
    const float* p = r.ptr<float>(i);
    Vec acc = cv::v_setzero_f32();
    int x = 0;
    for (; x + kLanes <= n; x += kLanes) {
      Vec o = cv::v_setzero_f32();
      for (int k = 0; k < kTaps; ++k)
        o = cv::v_fma(cv::v_load(p + x + k), cv::v_setall_f32(kDiff6[k]), o);
      acc = cv::v_fma(o, o, acc);
    }
    double row = cv::v_reduce_sum(acc);
    for (; x < n; ++x) {
      float o = 0;
      for (int k = 0; k < kTaps; ++k) o += kDiff6[k] * p[x + k];
      row += double(o) * o;
    }
    sum += row;
  }
  return sum / (double(n) * r.rows);
}

/// Variance over rows of a D6y-filtered row term, less its sampling part, per unit of the
/// unfiltered term (/ 924); 0 unless it stands kSignificanceSigmas above the sampling spread.
double row_term_variance(const std::vector<double>& v, double sampling) {
  if (v.size() < 2) return 0;
  double m = 0, m2 = 0;
  for (double q : v) {
    m += q;
    m2 += q * q;
  }
  m /= double(v.size());
  const double var = m2 / double(v.size()) - m * m;
  const double spread = sampling * std::sqrt(2.0 * kDiff6VarianceInflation / double(v.size()));
  const double excess = var - sampling;
  return excess > kSignificanceSigmas * spread ? excess / kBinomial6AxisGain : 0.0;
}

}  // namespace

SnrEstimate structured_snr(const cv::Mat& m, double total) {
  if (m.rows < kMinStructureRows || m.cols < kMinStructureCols) {
    const double nv = noise_var_highpass(m);  // too small for row statistics: white only
    SnrEstimate e = make_estimate(total - nv, nv, "highpass");
    e.white_noise_std = e.noise_std;
    return e;
  }
  cv::Mat1f f;
  m.convertTo(f, CV_32F);
  const AcrossLines al = across_lines(f);
  const RowTerms t = row_terms(al);
  const auto rho_seen = along_line_correlation(t.residual, al.dy);
  const auto rho = correction_correlation(rho_seen);
  double gain_x = kDiff6Acf[0], rho_sum = 1;
  for (int lag = 1; lag <= kMaxLag; ++lag) {
    gain_x += 2 * kDiff6Acf[lag] * rho[lag];
    rho_sum += 2 * rho[lag];
  }
  rho_sum = std::max(rho_sum, 0.1);
  std::string_view method = "highpass";
  double white = 0;
  if (gain_x > kDiff6Acf[0] / kFastScanCorrelationRatio) {
    white = diff6_x_mean_square(al.r) / (kBinomial6AxisGain * gain_x);
  } else {  // noise so correlated along x that the 2-D filter cannot be trusted
    white = t.residual_var / kBinomial6AxisGain;
    method = "highpass_slow_scan";
  }
  const double line = row_term_variance(t.offset, rho_sum * t.offset_sampling);
  double gain = row_term_variance(t.gain, rho_sum * t.gain_sampling);
  double shift = row_term_variance(t.shift, rho_sum * t.shift_sampling);
  // Errors in variables: the smoothed lines carry noise (white / 3 in s, half of it less the
  // lag-2 correlation in s'), which attenuates the slopes; undo it.
  const double s_noise = white * kSavGol7Gain;
  const double sd_noise = 0.5 * s_noise * (1 - rho[2]);
  if (t.signal_row_var > 2 * s_noise)
    gain *= std::pow(t.signal_row_var / (t.signal_row_var - s_noise), 2);
  if (t.slope_var > 2 * sd_noise) shift *= std::pow(t.slope_var / (t.slope_var - sd_noise), 2);
  const double gain_within = gain * std::max(0.0, t.signal_row_var - s_noise);
  const double noise = white + line + gain_within;
  SnrEstimate e = make_estimate(total - noise, noise, method);
  e.white_noise_std = std::sqrt(std::max(0.0, white));
  e.line_noise_fraction = noise > 0 ? std::clamp(line / noise, 0.0, 1.0) : 0.0;
  e.scan_correlation = rho_seen[1];
  e.jitter_px = std::sqrt(std::max(0.0, shift));
  return e;
}

}  // namespace semservo::vision::detail
