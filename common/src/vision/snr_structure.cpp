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
constexpr int kMaxLag = 6;
// Autocorrelation of the 6th difference at lags 0..6: its white-noise gain for noise of
// correlation rho(t) along the filter is a(0) + 2 sum a(t) rho(t).
constexpr std::array<double, kMaxLag + 1> kDiff6Acf{924, -792, 495, -220, 66, -12, 1};
// The D6y-filtered row terms of neighbouring rows are correlated (the filter's
// autocorrelation): their sample variance spreads as if there were 1 + 2 sum (a(t)/a(0))^2
// = 3.17 times fewer rows.
constexpr double kDiff6VarianceInflation = 3.17;
constexpr double kSignificanceSigmas = 4.0;  // row terms below this are reported as 0
// sum_k c_k^4 (r's 4th cumulant over the noise's) and sum_k (w_k c_k)^2, w the smoother.
constexpr double kDiff6FourthPowers = 263844;
constexpr double kSavGolDiffProducts = 36456.0 / 441;
constexpr int kMinStructureRows = 24, kMinStructureCols = 24;
constexpr int kRegressors = 4;  // 1, s - mean(s), s', s''
constexpr double kCorrelationFloor = 0.04;
using Vec = cv::v_float32x4;  // OpenCV's portable 128-bit SIMD (scalar where there is none)
constexpr int kLanes = Vec::nlanes;

/// The 6th difference across lines (r) and the smoothed lines (s), for lines 3..H-4.
struct AcrossLines {
  cv::Mat1f r, s;
};

AcrossLines across_lines(const cv::Mat1f& f) {
  const int rows = f.rows - kTaps + 1;
  AcrossLines a{cv::Mat1f(rows, f.cols), cv::Mat1f(rows, f.cols)};
  for (int i = 0; i < rows; ++i) {
    const float* p[kTaps];
    for (int k = 0; k < kTaps; ++k) p[k] = f.ptr<float>(i + k);
    float* r = a.r.ptr<float>(i);
    float* s = a.s.ptr<float>(i);
    int x = 0;
    for (; x + kLanes <= f.cols; x += kLanes) {
      Vec vr = cv::v_setzero_f32(), vs = vr;
      for (int k = 0; k < kTaps; ++k) {
        const Vec v = cv::v_load(p[k] + x);
        vr = cv::v_fma(v, cv::v_setall_f32(kDiff6[k]), vr);
        vs = cv::v_fma(v, cv::v_setall_f32(kSavGol7[k]), vs);
      }
      cv::v_store(r + x, vr);
      cv::v_store(s + x, vs);
    }
    for (; x < f.cols; ++x) {
      r[x] = s[x] = 0;
      for (int k = 0; k < kTaps; ++k) {
        r[x] += kDiff6[k] * p[k][x];
        s[x] += kSavGol7[k] * p[k][x];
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

/// sum_x a[x], SIMD partial sums.
float sum(const float* a, int n) {
  Vec acc = cv::v_setzero_f32();
  int x = 0;
  for (; x + kLanes <= n; x += kLanes) acc += cv::v_load(a + x);
  float s = cv::v_reduce_sum(acc);
  for (; x < n; ++x) s += a[x];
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

/// Mean squares of the two x differences (sums while the rows are added).
struct XDifferences {
  double d6 = 0, mid = 0;
  double m2 = 0, m4 = 0;  // of the input itself (r: the noise's kurtosis)
  long pixels = 0;
  void normalise() {
    const double n = double(std::max(1L, pixels));
    d6 /= n;
    mid /= n;
    m2 /= n;
    m4 /= n;
  }
};

/// The per-row regression of r on {1, s - mean s, s', s''}, pooled over rows.
struct RowTerms {
  std::vector<double> offset, gain, shift;  // coefficients per row (of 1, s - mean s, s')
  double offset_sampling = 0, gain_sampling = 0, shift_sampling = 0;  // their sampling var
  double gain_kurtosis_weight = 0;  // mean over rows of n inv(X^T X)_11^2 (see row_terms)
  double signal_row_var = 0;        // mean over rows of var_x(s)
  double slope_var = 0;             // mean over rows of mean_x(s'^2)
  double residual_var = 0;          // of the regression's residual, per pixel
  long pixels = 0;
  XDifferences raw;    // of r
  cv::Mat1f residual;  // r less the row fit, x = 1..W-2
};

// Two differences along x of the across-line residual (so two separable 2-D differences, both
// the 6th difference across lines): D6x, centred on the Nyquist frequency, and
// kMidBand = (1 - z)^4 (1 + z), centred near 0.3 cycles/px. The blurred signal barely passes
// either; noise passes each with its gain for the noise's correlation along x.
constexpr std::array<float, 6> kMidBand{1, -3, 2, 2, -3, 1};
constexpr std::array<double, 6> kMidBandAcf{28, -14, -8, 13, -6, 1};  // its autocorrelation

/// Adds the sums of squares of the two x differences of one row to t.
void add_x_differences(const float* p, int w, XDifferences& t) {
  const int n = w - kTaps + 1;
  if (n <= 0) return;
  Vec a6 = cv::v_setzero_f32(), am = a6, a2 = a6, a4 = a6;
  int x = 0;
  for (; x + kLanes <= n; x += kLanes) {
    const Vec v0 = cv::v_load(p + x), q = v0 * v0;
    a2 += q;
    a4 = cv::v_fma(q, q, a4);
    Vec o6 = cv::v_setzero_f32(), om = o6;
    for (int k = 0; k < kTaps; ++k) {
      const Vec v = cv::v_load(p + x + k);
      o6 = cv::v_fma(v, cv::v_setall_f32(kDiff6[k]), o6);
      if (k < 6) om = cv::v_fma(v, cv::v_setall_f32(kMidBand[k]), om);
    }
    a6 = cv::v_fma(o6, o6, a6);
    am = cv::v_fma(om, om, am);
  }
  double s6 = cv::v_reduce_sum(a6), sm = cv::v_reduce_sum(am);
  double s2 = cv::v_reduce_sum(a2), s4 = cv::v_reduce_sum(a4);
  for (; x < n; ++x) {
    const double q = double(p[x]) * p[x];
    s2 += q;
    s4 += q * q;
    float o6 = 0, om = 0;
    for (int k = 0; k < kTaps; ++k) o6 += kDiff6[k] * p[x + k];
    for (int k = 0; k < 6; ++k) om += kMidBand[k] * p[x + k];
    s6 += double(o6) * o6;
    sm += double(om) * om;
  }
  t.d6 += s6;
  t.mid += sm;
  t.m2 += s2;
  t.m4 += s4;
  t.pixels += n;
}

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
  const float mean = sum(s + 1, n) / float(n);
  for (int x = 1; x <= n; ++x) {
    u1[x - 1] = s[x] - mean;
    u2[x - 1] = 0.5f * (s[x + 1] - s[x - 1]);
    u3[x - 1] = s[x + 1] + s[x - 1] - 2.f * s[x];
  }
  std::array<double, 16> a{};
  std::array<double, 4> b{};
  normal_equations(u1, u2, u3, r + 1, n, a, b);
  std::array<double, 4> c{}, inv{};
  if (!solve4(a, b, c, inv)) {  // a flat row (no signal along x): its mean only
    c = {b[0] / n, 0, 0, 0};
    inv = {1.0 / n, 0, 0, 0};
  }
  const float c0 = float(c[0]), c1 = float(c[1]), c2 = float(c[2]), c3 = float(c[3]);
  for (int x = 0; x < n; ++x) e[x] = r[x + 1] - c0 - c1 * u1[x] - c2 * u2[x] - c3 * u3[x];
  const double rss = dot(e, e, n);
  const double sigma2 = rss / std::max(1, n - kRegressors);
  t.residual_var += rss;
  t.pixels += n;
  add_x_differences(r, w, t.raw);
  t.offset.push_back(c[0]);
  t.gain.push_back(c[1]);
  t.shift.push_back(c[2]);
  t.offset_sampling += sigma2 * inv[0];
  t.gain_sampling += sigma2 * inv[1];
  t.gain_kurtosis_weight += n * inv[1] * inv[1];
  t.shift_sampling += sigma2 * inv[2];
  t.signal_row_var += a[5] / n;
  t.slope_var += a[10] / n;
}

RowTerms row_terms(const AcrossLines& al) {
  RowTerms t;
  const int w = al.r.cols;
  std::vector<float> buf(3 * std::size_t(w));
  t.residual.create(al.r.rows, w - 2);
  for (int i = 0; i < al.r.rows; ++i)
    regress_row(al.r.ptr<float>(i), al.s.ptr<float>(i), w, buf, t.residual.ptr<float>(i), t);
  const double rows = double(al.r.rows);
  t.offset_sampling /= rows;
  t.gain_sampling /= rows;
  // The smoothed line s and r share pixels: uncorrelated (sum_k w_k c_k = 0), but for noise
  // with excess kurtosis k4 (few counts per pixel: heavy tails) not independent, and the gain
  // slope spreads by k4 sum_k (w_k c_k)^2 n inv_11^2 more than sigma^2 inv_11 says (without
  // this, noise-only frames of the simulator's blind detector read "gain noise" and, through
  // the row fit, -9 to -15 dB instead of the white estimator's -27 to -40 dB).
  t.raw.normalise();
  const double k4 = std::max(0.0, (t.raw.m4 - 3 * t.raw.m2 * t.raw.m2) / kDiff6FourthPowers);
  t.gain_sampling += k4 * kSavGolDiffProducts * t.gain_kurtosis_weight / rows;
  t.shift_sampling /= rows;
  t.signal_row_var /= rows;
  t.slope_var /= rows;
  t.residual_var /= double(std::max(1L, t.pixels));
  return t;
}

XDifferences x_differences(const cv::Mat1f& m) {
  XDifferences d;
  for (int i = 0; i < m.rows; ++i) add_x_differences(m.ptr<float>(i), m.cols, d);
  d.normalise();
  return d;
}

/// White-noise gain of a filter with autocorrelation `acf` for noise of correlation rho^t.
template <std::size_t N>
double correlated_gain(const std::array<double, N>& acf, double rho) {
  double g = acf[0], p = 1;
  for (std::size_t t = 1; t < N; ++t) g += 2 * acf[t] * (p *= rho);
  return g;
}

/// The lag-1 correlation rho along x of noise correlated as rho^t (a first-order causal
/// filter: the detector's bandwidth) from the ratio of the two differences' mean squares:
/// the mid-band one loses less to a positive correlation than the Nyquist one.
double fit_correlation(const XDifferences& d) {
  auto ratio = [](double rho) {
    return correlated_gain(kMidBandAcf, rho) / kMidBandAcf[0] /
           (correlated_gain(kDiff6Acf, rho) / kDiff6Acf[0]);
  };
  if (!(d.d6 > 0)) return 0;
  const double seen = d.mid / kMidBandAcf[0] / (d.d6 / kDiff6Acf[0]);
  double lo = -0.6, hi = 0.9;  // ratio() rises monotonically over this range
  if (seen <= ratio(lo)) return lo;
  if (seen >= ratio(hi)) return hi;
  for (int it = 0; it < 40; ++it) {
    const double mid = 0.5 * (lo + hi);
    (ratio(mid) < seen ? lo : hi) = mid;
  }
  return 0.5 * (lo + hi);
}

/// The correlation the white-noise gain is corrected for: faded out below kCorrelationFloor
/// (fully applied from twice that), where signal leaking through the mid-band difference
/// could read as correlation, so white noise keeps its accuracy.
double correction_correlation(double rho) {
  return rho * std::clamp((std::abs(rho) - kCorrelationFloor) / kCorrelationFloor, 0.0, 1.0);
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
  // The row fit removes the jitter (and gain) terms from r before the x differences, but on
  // heavy-tailed noise (a few counts per pixel) it also fits away some noise (13 % of a pure
  // noise frame's variance): it is used only where jitter or gain noise is there to remove.
  const double shift_seen = row_term_variance(t.shift, t.shift_sampling);
  const double gain_seen = row_term_variance(t.gain, t.gain_sampling);
  const XDifferences xd = shift_seen > 0 || gain_seen > 0 ? x_differences(t.residual) : t.raw;
  const double rho_seen = fit_correlation(xd);
  const double rho = correction_correlation(rho_seen);
  const double gain_x = correlated_gain(kDiff6Acf, rho);
  const double rho_sum = std::max(0.1, (1 + rho) / (1 - rho));  // 1 + 2 sum rho^t
  std::string_view method = "highpass";
  // The across-line residual alone (the slow-scan estimate) is right whatever the correlation
  // along x, with more signal leakage. Noise correlated along x so strongly, or so unlike a
  // first-order filter, that it reads kFastScanCorrelationRatio times the corrected 2-D
  // estimate (or the 2-D gain falls below 1/ratio) cannot be trusted to the 2-D filter.
  const double slow_scan = t.residual_var / kBinomial6AxisGain;
  double white = xd.d6 / (kBinomial6AxisGain * std::max(gain_x, 1e-9));
  if (gain_x <= kDiff6Acf[0] / kFastScanCorrelationRatio ||
      slow_scan > kFastScanCorrelationRatio * white) {
    white = slow_scan;
    method = "highpass_slow_scan";
  }
  const double line = row_term_variance(t.offset, rho_sum * t.offset_sampling);
  double gain = row_term_variance(t.gain, rho_sum * t.gain_sampling);
  double shift = row_term_variance(t.shift, rho_sum * t.shift_sampling);
  // Errors in variables: the smoothed lines carry noise (white / 3 in s, half of it less the
  // lag-2 correlation in s'), which attenuates the slopes; undo it.
  const double s_noise = white * kSavGol7Gain;
  const double sd_noise = 0.5 * s_noise * (1 - rho * rho);
  if (t.signal_row_var > 2 * s_noise)
    gain *= std::pow(t.signal_row_var / (t.signal_row_var - s_noise), 2);
  if (t.slope_var > 2 * sd_noise) shift *= std::pow(t.slope_var / (t.slope_var - sd_noise), 2);
  const double gain_within = gain * std::max(0.0, t.signal_row_var - s_noise);
  const double noise = white + line + gain_within;
  SnrEstimate e = make_estimate(total - noise, noise, method);
  e.white_noise_std = std::sqrt(std::max(0.0, white));
  e.line_noise_fraction = noise > 0 ? std::clamp(line / noise, 0.0, 1.0) : 0.0;
  e.scan_correlation = rho_seen;
  e.jitter_px = std::sqrt(std::max(0.0, shift));
  return e;
}

}  // namespace semservo::vision::detail
