// Single-image SNR estimators: the thesis' median method (eq. 3.9-3.13) and better ones. See
// snr.hpp for the methods and why the default one works.
#include "semservo/vision/snr.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <stdexcept>
#include <string>
#include <type_traits>

#include <opencv2/imgproc.hpp>

#include "semservo/vision/sharpness.hpp"  // checked_region

namespace semservo::vision {
namespace {

constexpr int kMinRegionPx = 8;  // smallest ROI side any estimator accepts

enum class Method {
  highpass,
  highpass_white,
  highpass_slow_scan,
  highpass_mad,
  immerkaer,
  acf_nn,
  median
};

struct MethodName {
  Method method;
  std::string_view name;
};

constexpr std::array<MethodName, 7> kMethods{{
    {Method::highpass, "highpass"},
    {Method::highpass_white, "highpass_white"},
    {Method::highpass_slow_scan, "highpass_slow_scan"},
    {Method::highpass_mad, "highpass_mad"},
    {Method::immerkaer, "immerkaer"},
    {Method::acf_nn, "acf_nn"},
    {Method::median, "median"},
}};

Method parse_method(const std::string& name) {
  const std::string_view n = name.empty() ? kDefaultSnrMethod : std::string_view(name);
  for (const auto& m : kMethods) {
    if (m.name == n) return m.method;
  }
  std::string known;
  for (const auto& m : kMethods) known += (known.empty() ? "" : ", ") + std::string(m.name);
  throw std::invalid_argument("SNR: unknown method '" + name + "' (known: " + known + ")");
}

/// SNR in dB from the two standard deviations, with the documented caps instead of +-inf/NaN.
SnrEstimate make_estimate(double signal_var, double noise_var, std::string_view method) {
  SnrEstimate e;
  e.method = std::string(method);
  e.signal_std = std::sqrt(std::max(0.0, signal_var));
  e.noise_std = std::sqrt(std::max(0.0, noise_var));
  if (!std::isfinite(e.signal_std) || !std::isfinite(e.noise_std)) {
    throw std::invalid_argument("SNR: image statistics are not finite");
  }
  if (e.signal_std <= 0) {
    e.snr_db = kSnrFloorDb;
  } else if (e.noise_std <= 0) {
    e.snr_db = kSnrCapDb;
  } else {
    e.snr_db = std::clamp(20.0 * std::log10(e.signal_std / e.noise_std), kSnrFloorDb, kSnrCapDb);
  }
  return e;
}

double total_variance(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0] * sd[0];
}

cv::Mat1f to_float(const cv::Mat& m) {
  cv::Mat1f f;
  m.convertTo(f, CV_32F);
  return f;
}

/// Separable filter `k` along x and y; returns only the pixels whose support lies inside.
cv::Mat1f valid_response(const cv::Mat& m, const cv::Mat1f& k) {
  const cv::Mat1f f = to_float(m);
  cv::Mat1f out;
  cv::sepFilter2D(f, out, CV_32F, k, k, cv::Point(-1, -1), 0, cv::BORDER_REPLICATE);
  const int b = k.total() / 2;
  return out(cv::Rect(b, b, m.cols - 2 * b, m.rows - 2 * b));
}

// 6th-order finite difference (binomial coefficients of (1 - z)^6). Its white-noise gain per
// axis is C(12, 6) = 924. Orders 2 and 4 leak measurably more signal on images whose beam
// sigma is 0.7-1 px (at 30 dB, -0.9 and -0.07 dB with a 1 px beam); 8 gains little more.
const cv::Mat1f& binomial_difference6() {
  static const cv::Mat1f k = (cv::Mat1f(1, 7) << 1, -6, 15, -20, 15, -6, 1);
  return k;
}
constexpr double kBinomial6AxisGain = 924.0;
constexpr double kBinomial6Gain = kBinomial6AxisGain * kBinomial6AxisGain;

// Noise variance from the 6th-order separable difference (the default estimator).
double noise_var_highpass(const cv::Mat& m) {
  const cv::Mat1f r = valid_response(m, binomial_difference6());
  return cv::norm(r, cv::NORM_L2SQR) / double(r.total()) / kBinomial6Gain;
}

// The same difference along the slow-scan axis (y) only: valid for noise that is white between
// lines but correlated along them (detector bandwidth), at the price of more signal leakage.
double noise_var_slow_scan(const cv::Mat& m) {
  const cv::Mat1f f = to_float(m);
  cv::Mat1f out;
  static const cv::Mat1f one = (cv::Mat1f(1, 1) << 1.0f);
  cv::sepFilter2D(f, out, CV_32F, one, binomial_difference6(), cv::Point(-1, -1), 0,
                  cv::BORDER_REPLICATE);
  const cv::Mat1f r = out(cv::Rect(0, 3, m.cols, m.rows - 6));
  return cv::norm(r, cv::NORM_L2SQR) / double(r.total()) / kBinomial6AxisGain;
}

// White noise passes both filters with the same variance; their signal leakage differs by a
// few tenths of a grey level squared. Noise correlated along the fast-scan axis is cut by the
// x part of the 2-D filter (a 3-tap detector response already reads 17x low), so a slow-scan
// estimate this much larger means the 2-D one cannot be trusted.
constexpr double kFastScanCorrelationRatio = 3.0;

double noise_var_highpass_mad(const cv::Mat& m) {
  const cv::Mat1f r = valid_response(m, binomial_difference6());
  std::vector<float> a;
  a.reserve(r.total());
  for (int y = 0; y < r.rows; ++y) {
    const float* p = r.ptr<float>(y);
    for (int x = 0; x < r.cols; ++x) a.push_back(std::abs(p[x]));
  }
  auto mid = a.begin() + a.size() / 2;
  std::nth_element(a.begin(), mid, a.end());
  const double sigma = 1.482602218505602 * double(*mid) / kBinomial6AxisGain;
  return sigma * sigma;
}

// Immerkaer, "Fast noise variance estimation", CVIU 64(2), 1996.
double noise_var_immerkaer(const cv::Mat& m) {
  static const cv::Mat1f k = (cv::Mat1f(1, 3) << 1, -2, 1);
  const cv::Mat1f r = valid_response(m, k);
  const double mean_abs = cv::norm(r, cv::NORM_L1) / double(r.total());
  const double sigma = std::sqrt(M_PI / 2.0) * mean_abs / 6.0;
  return sigma * sigma;
}

// Autocovariance along the slow-scan axis (rows), lags 0..1.
std::array<double, 2> acf_slow_scan(const cv::Mat& m) {
  cv::Mat1d z;
  m.convertTo(z, CV_64F);
  z -= cv::mean(z)[0];
  std::array<double, 2> r{};
  for (int k = 0; k < 2; ++k) {
    const cv::Mat a = z(cv::Rect(0, 0, z.cols, z.rows - k));
    const cv::Mat b = z(cv::Rect(0, k, z.cols, z.rows - k));
    r[k] = a.dot(b) / double(a.total());
  }
  return r;
}

template <class T>
void noise_moments(const cv::Mat& g, const cv::Mat& f, double& mean, double& var) {
  // 8-bit rows fit 32-bit sums (|d| <= 255, d^2 <= 65025) up to 33000 px; 16-bit need 64 bits.
  using Acc = std::conditional_t<sizeof(T) == 1, std::int32_t, std::int64_t>;
  std::int64_t s = 0;
  double s2 = 0;
  for (int y = 0; y < g.rows; ++y) {
    const T* a = g.ptr<T>(y);
    const T* b = f.ptr<T>(y);
    Acc rs = 0;
    Acc rs2 = 0;
    for (int x = 0; x < g.cols; ++x) {
      const Acc d = Acc(a[x]) - Acc(b[x]);
      rs += d;
      rs2 += d * d;
    }
    s += rs;
    s2 += double(rs2);
  }
  const double n = double(g.total());
  mean = double(s) / n;
  var = std::max(0.0, s2 / n - mean * mean);
}

// ---- The default estimator: white noise plus line-correlated noise (see snr.hpp) ----------

constexpr int kTaps = 7;  // the 6th-order difference and its companion smoother
constexpr std::array<float, kTaps> kDiff6{1, -6, 15, -20, 15, -6, 1};
// Quadratic Savitzky-Golay smoother over 7 lines (weights / 21): a quadratic in the line
// offset, so the 6th difference is orthogonal to it (sum of products 0) and the noise of the
// smoothed line is uncorrelated with the difference's; it keeps the signal's curvature across
// lines, which a box mean would blur into the regressors.
constexpr std::array<float, kTaps> kSavGol7{-2.f / 21, 3.f / 21, 6.f / 21, 7.f / 21,
                                            6.f / 21,  3.f / 21, -2.f / 21};
constexpr double kSavGol7Gain = 1.0 / 3.0;  // white-noise gain: sum of squared weights
// Least-squares slope across the 7 lines (linear in the offset: also orthogonal to the 6th
// difference, so its noise is independent of the difference's for Gaussian noise).
constexpr std::array<float, kTaps> kSlope7{-3.f / 28, -2.f / 28, -1.f / 28, 0.f,
                                           1.f / 28,  2.f / 28,  3.f / 28};
constexpr int kMaxLag = 6;
// Autocorrelation of the 6th difference at lags 0..6: its white-noise gain for noise of
// correlation rho(t) along the filter is a(0) + 2 sum a(t) rho(t).
constexpr std::array<double, kMaxLag + 1> kDiff6Acf{924, -792, 495, -220, 66, -12, 1};
// Rows of D6y-filtered row terms are correlated (the filter's autocorrelation): their sample
// variance has the spread of sum_t (a(t)/a(0))^2 ~ 3.17 times fewer independent rows.
constexpr double kDiff6VarianceInflation = 3.17;
constexpr double kSignificanceSigmas = 3.0;  // row terms below this are reported as 0
constexpr int kMinStructureRows = 24, kMinStructureCols = 24;
constexpr int kRegressors = 4;  // 1, s - mean(s), s', s''
constexpr int kSegmentPx = 32;  // row segments for the noise's correlation along x
constexpr double kCorrelationFloor = 0.04;

/// The 6th difference across lines (r) and the smoothed lines (s) for lines 3..H-4.
struct AcrossLines {
  cv::Mat1f r, s, dy;  // dy: the signal's slope across lines
};

AcrossLines across_lines(const cv::Mat1f& f) {
  const int rows = f.rows - kTaps + 1;
  AcrossLines a{cv::Mat1f(rows, f.cols, 0.f), cv::Mat1f(rows, f.cols, 0.f),
                cv::Mat1f(rows, f.cols, 0.f)};
  for (int i = 0; i < a.r.rows; ++i) {
    float* r = a.r.ptr<float>(i);
    float* s = a.s.ptr<float>(i);
    float* d = a.dy.ptr<float>(i);
    for (int k = 0; k < kTaps; ++k) {
      const float* p = f.ptr<float>(i + k);
      const float c = kDiff6[k], w = kSavGol7[k], v = kSlope7[k];
      for (int x = 0; x < f.cols; ++x) {
        r[x] += c * p[x];
        s[x] += w * p[x];
        d[x] += v * p[x];
      }
    }
  }
  return a;
}

/// Solves the 4x4 normal equations (Cholesky) and the inverse's diagonal.
bool solve4(const std::array<double, 16>& xtx, const std::array<double, 4>& xty,
            std::array<double, 4>& coef, std::array<double, 4>& inv_diag) {
  double l[4][4] = {};
  for (int j = 0; j < 4; ++j) {
    double d = xtx[j * 4 + j];
    for (int k = 0; k < j; ++k) d -= l[j][k] * l[j][k];
    if (!(d > 1e-12 * (xtx[j * 4 + j] + 1e-30))) return false;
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

/// Per-row regression of r on {1, s - mean s, s', s''} and what is pooled over rows.
struct RowTerms {
  std::vector<double> offset, gain, shift;  // coefficients per row (intercept, s, s')
  double offset_sampling = 0, gain_sampling = 0, shift_sampling = 0;  // mean sampling variance
  double signal_row_var = 0;                                          // mean over rows of var_x(s)
  double slope_var = 0;                                               // mean over rows of var_x(s')
  // Residual autocovariance along x, lags 0..6, per row segment of kSegmentPx.
  std::vector<std::array<float, kMaxLag + 2>> segments;
  long pixels = 0;
  double y_mean_square = 0;  // of the residual, per pixel
};

// One row: regressors, normal equations, coefficients, residual autocovariance.
void regress_row(const float* r, const float* s, const float* dy, int w, std::vector<float>& buf,
                 RowTerms& t) {
  const int n = w - 2;  // x = 1..w-2 (s' and s'' need both neighbours)
  double mean = 0;
  for (int x = 1; x <= n; ++x) mean += s[x];
  mean /= n;
  float* u1 = buf.data();
  float* u2 = u1 + n;
  float* u3 = u2 + n;
  float* e = u3 + n;
  for (int x = 1; x <= n; ++x) {
    u1[x - 1] = float(s[x] - mean);
    u2[x - 1] = 0.5f * (s[x + 1] - s[x - 1]);
    u3[x - 1] = s[x + 1] + s[x - 1] - 2.f * s[x];
  }
  std::array<double, 16> a{};
  std::array<double, 4> b{};
  {
    float s2 = 0, s3 = 0, s11 = 0, s12 = 0, s13 = 0, s22 = 0, s23 = 0, s33 = 0;
    float r0 = 0, r1 = 0, r2 = 0, r3 = 0;
    for (int x = 0; x < n; ++x) {
      const float y = r[x + 1];
      s2 += u2[x];
      s3 += u3[x];
      s11 += u1[x] * u1[x];
      s12 += u1[x] * u2[x];
      s13 += u1[x] * u3[x];
      s22 += u2[x] * u2[x];
      s23 += u2[x] * u3[x];
      s33 += u3[x] * u3[x];
      r0 += y;
      r1 += u1[x] * y;
      r2 += u2[x] * y;
      r3 += u3[x] * y;
    }
    a = {double(n), 0, s2, s3, 0, s11, s12, s13, s2, s12, s22, s23, s3, s13, s23, s33};
    b = {r0, r1, r2, r3};
  }
  std::array<double, 4> c{}, inv{};
  if (!solve4(a, b, c, inv)) return;
  double rss = 0;
  for (int x = 0; x < n; ++x) {
    e[x] = float(r[x + 1] - c[0] - c[1] * u1[x] - c[2] * u2[x] - c[3] * u3[x]);
    rss += double(e[x]) * e[x];
  }
  for (int x0 = 0; x0 + kSegmentPx <= n; x0 += kSegmentPx) {
    std::array<float, kMaxLag + 2> seg{};
    for (int lag = 0; lag <= kMaxLag; ++lag) {
      float acc = 0;
      for (int x = x0; x < x0 + kSegmentPx - kMaxLag; ++x) acc += e[x] * e[x + lag];
      seg[lag] = acc;
    }
    float edge = 0;
    for (int x = x0; x < x0 + kSegmentPx; ++x) edge += dy[x + 1] * dy[x + 1];
    seg[kMaxLag + 1] = edge;
    t.segments.push_back(seg);
  }
  const double sigma2 = rss / std::max(1, n - kRegressors);
  t.y_mean_square += rss;
  t.offset.push_back(c[0]);
  t.gain.push_back(c[1]);
  t.shift.push_back(c[2]);
  t.offset_sampling += sigma2 * inv[0];
  t.gain_sampling += sigma2 * inv[1];
  t.shift_sampling += sigma2 * inv[2];
  t.signal_row_var += a[5] / n;
  t.slope_var += a[10] / n;
  t.pixels += n;
}

/// Correlation of the noise along x at lags 0..6 from the residual's row segments. The signal
/// that leaks through the difference across lines (at edges running along x) is smooth along
/// x and would read as correlated noise (0.14 at 30 dB on a sharp synthetic scene); it sits
/// where the signal changes across lines, so only the half of the segments where the signal's
/// slope across lines is lower is pooled (that leaves ~0.03). The slope's noise is independent
/// of the residual's, so the selection does not bias the noise's correlation.
std::array<double, kMaxLag + 1> along_line_correlation(
    std::vector<std::array<float, kMaxLag + 2>> segments) {
  std::array<double, kMaxLag + 1> rho{1, 0, 0, 0, 0, 0, 0};
  if (segments.empty()) return rho;
  auto mid = segments.begin() + segments.size() / 2;
  std::nth_element(segments.begin(), mid, segments.end(),
                   [](const auto& a, const auto& b) { return a[kMaxLag + 1] < b[kMaxLag + 1]; });
  std::array<double, kMaxLag + 1> sum{};
  for (auto it = segments.begin(); it != mid + 1; ++it)
    for (int lag = 0; lag <= kMaxLag; ++lag) sum[lag] += (*it)[lag];
  if (!(sum[0] > 0)) return rho;
  for (int lag = 1; lag <= kMaxLag; ++lag) rho[lag] = std::clamp(sum[lag] / sum[0], -1.0, 1.0);
  return rho;
}

/// The correlation the white-noise gain is corrected for. Signal leaking through the
/// difference across lines (edges along x) is smooth along x and reads as a correlation of
/// up to ~0.04 on clean, sharp frames at 25-30 dB; below kCorrelationFloor the correction is
/// faded out (fully applied from twice that), so white noise keeps its accuracy.
std::array<double, kMaxLag + 1> correction_correlation(std::array<double, kMaxLag + 1> rho) {
  const double weight =
      std::clamp((std::abs(rho[1]) - kCorrelationFloor) / kCorrelationFloor, 0.0, 1.0);
  for (int lag = 1; lag <= kMaxLag; ++lag) rho[lag] *= weight;
  return rho;
}

RowTerms row_terms(const AcrossLines& al) {
  RowTerms t;
  const int w = al.r.cols;
  std::vector<float> buf(4 * std::size_t(w));
  for (int i = 0; i < al.r.rows; ++i)
    regress_row(al.r.ptr<float>(i), al.s.ptr<float>(i), al.dy.ptr<float>(i), w, buf, t);
  const double rows = double(std::max<std::size_t>(1, t.offset.size()));
  t.offset_sampling /= rows;
  t.gain_sampling /= rows;
  t.shift_sampling /= rows;
  t.signal_row_var /= rows;
  t.slope_var /= rows;
  t.y_mean_square /= double(std::max(1L, t.pixels));
  return t;
}

// Mean square of the 6th difference along x of r (the separable 2-D difference), per pixel.
double diff6_x_mean_square(const cv::Mat1f& r) {
  double sum = 0;
  const int n = r.cols - kTaps + 1;
  std::vector<float> out(std::size_t(std::max(0, n)));
  for (int i = 0; i < r.rows; ++i) {
    const float* p = r.ptr<float>(i);
    std::fill(out.begin(), out.end(), 0.f);
    for (int k = 0; k < kTaps; ++k) {
      const float c = kDiff6[k];
      for (int x = 0; x < n; ++x) out[x] += c * p[x + k];
    }
    float acc = 0;
    for (int x = 0; x < n; ++x) acc += out[x] * out[x];
    sum += acc;
  }
  return sum / (double(n) * r.rows);
}

/// Variance over rows of a D6y-filtered row term, minus its sampling part, per unit of the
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

SnrEstimate structured_snr(const cv::Mat& m, double total) {
  if (m.rows < kMinStructureRows || m.cols < kMinStructureCols) {
    const double nv = noise_var_highpass(m);  // too small for row statistics: white only
    SnrEstimate e = make_estimate(total - nv, nv, "highpass");
    e.white_noise_std = e.noise_std;
    return e;
  }
  const AcrossLines al = across_lines(to_float(m));
  const RowTerms t = row_terms(al);
  const auto rho_seen = along_line_correlation(t.segments);
  const auto rho = correction_correlation(rho_seen);
  const double c0 = t.y_mean_square;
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
    white = c0 / kBinomial6AxisGain;
    method = "highpass_slow_scan";
  }
  const double line = row_term_variance(t.offset, rho_sum * t.offset_sampling);
  double gain = row_term_variance(t.gain, rho_sum * t.gain_sampling);
  double shift = row_term_variance(t.shift, rho_sum * t.shift_sampling);
  // Errors in variables: the smoothed lines carry noise (white * 1/3, and half of it less the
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

// Sliding two-level (256 x 256) histogram median for 16-bit images and large kernels.
cv::Mat median16_histogram(const cv::Mat& src, int k) {
  const int r = k / 2;
  cv::Mat padded;
  cv::copyMakeBorder(src, padded, r, r, r, r, cv::BORDER_REPLICATE);
  cv::Mat out(src.size(), CV_16UC1);
  const int half = (k * k) / 2;  // median is the (half+1)-th smallest
  std::vector<int> coarse(256), fine(65536);
  for (int y = 0; y < src.rows; ++y) {
    std::fill(coarse.begin(), coarse.end(), 0);
    std::fill(fine.begin(), fine.end(), 0);
    auto add = [&](std::uint16_t v, int d) {
      coarse[v >> 8] += d;
      fine[v] += d;
    };
    for (int dy = 0; dy < k; ++dy) {
      const auto* p = padded.ptr<std::uint16_t>(y + dy);
      for (int dx = 0; dx < k; ++dx) add(p[dx], 1);
    }
    auto* o = out.ptr<std::uint16_t>(y);
    for (int x = 0; x < src.cols; ++x) {
      if (x > 0) {
        for (int dy = 0; dy < k; ++dy) {
          const auto* p = padded.ptr<std::uint16_t>(y + dy);
          add(p[x - 1], -1);
          add(p[x + k - 1], 1);
        }
      }
      int count = 0;
      int c = 0;
      while (count + coarse[c] <= half) count += coarse[c++];
      int v = c << 8;
      while (count + fine[v] <= half) count += fine[v++];
      o[x] = static_cast<std::uint16_t>(v);
    }
  }
  return out;
}

SnrEstimate median_snr(const cv::Mat& region, const SnrOptions& o) {
  cv::Mat g = o.equalize_histogram ? equalize_histogram(region) : region;
  const cv::Mat f_hat = median_filter(g, o.median_kernel);  // eq. 3.11
  double noise_mean = 0, noise_var = 0;                     // n = g - f_hat, eq. 3.12
  if (g.depth() == CV_8U) {
    noise_moments<std::uint8_t>(g, f_hat, noise_mean, noise_var);
  } else {
    noise_moments<std::uint16_t>(g, f_hat, noise_mean, noise_var);
  }
  return make_estimate(total_variance(f_hat), noise_var, "median");  // eq. 3.13
}

}  // namespace

std::vector<std::string> snr_method_names() {
  std::vector<std::string> v;
  for (const auto& m : kMethods) v.emplace_back(m.name);
  return v;
}

cv::Mat median_filter(const cv::Mat& image, int k) {
  if (k < 3 || k > 17 || k % 2 == 0) {
    throw std::invalid_argument("median filter: kernel size must be odd, 3..17, got " +
                                std::to_string(k));
  }
  const cv::Mat m = checked_region(image, {}, "median filter");
  if (m.depth() == CV_16U && k > 5) return median16_histogram(m, k);
  cv::Mat out;
  cv::medianBlur(m, out, k);
  return out;
}

cv::Mat equalize_histogram(const cv::Mat& image) {
  const cv::Mat m = checked_region(image, {}, "histogram equalisation");
  cv::Mat out;
  if (m.depth() == CV_8U) {
    cv::equalizeHist(m, out);
    return out;
  }
  std::vector<std::uint32_t> hist(65536, 0);
  for (int y = 0; y < m.rows; ++y) {
    const auto* p = m.ptr<std::uint16_t>(y);
    for (int x = 0; x < m.cols; ++x) ++hist[p[x]];
  }
  std::vector<std::uint16_t> lut(65536, 0);
  const double n = double(m.total());
  std::uint64_t cdf = 0;
  std::uint64_t cdf_min = 0;
  for (int v = 0; v < 65536; ++v) {
    if (hist[v] != 0 && cdf_min == 0) cdf_min = hist[v];
    cdf += hist[v];
    const double denom = n - double(cdf_min);
    lut[v] = denom > 0 ? static_cast<std::uint16_t>(std::lround(
                             std::max(0.0, double(cdf) - double(cdf_min)) / denom * 65535.0))
                       : 0;
  }
  out.create(m.size(), CV_16UC1);
  for (int y = 0; y < m.rows; ++y) {
    const auto* p = m.ptr<std::uint16_t>(y);
    auto* q = out.ptr<std::uint16_t>(y);
    for (int x = 0; x < m.cols; ++x) q[x] = lut[p[x]];
  }
  return out;
}

StructureEstimate estimate_structure(const cv::Mat& image, const cv::Rect& roi) {
  const cv::Mat region = checked_region(image, roi, "structure");
  if (region.cols < kMinRegionPx || region.rows < kMinRegionPx) {
    throw std::invalid_argument("structure: region " + std::to_string(region.cols) + "x" +
                                std::to_string(region.rows) + " is too small (needs at least 8x8)");
  }
  cv::Mat1d z;
  region.convertTo(z, CV_64F);
  for (int y = 0; y < z.rows; ++y) {
    cv::Mat1d row = z.row(y);
    row -= cv::mean(row)[0];
  }
  const cv::Mat a = z(cv::Rect(0, 0, z.cols, z.rows - 1));
  const cv::Mat b = z(cv::Rect(0, 1, z.cols, z.rows - 1));
  const double cross = a.dot(b);
  const double var = 0.5 * (a.dot(a) + b.dot(b));
  StructureEstimate e;
  e.pairs = double(a.total());
  if (var > 0) {
    e.line_correlation = std::clamp(cross / var, -1.0, 1.0);
    e.sigma = e.line_correlation * std::sqrt(e.pairs);
  }
  return e;
}

ClippedFraction clipped_fraction(const cv::Mat& image, const cv::Rect& roi) {
  const cv::Mat region = checked_region(image, roi, "clipping");
  const double full = region.depth() == CV_8U ? 255.0 : 65535.0;
  ClippedFraction c;
  const double n = double(region.total());
  c.black = double(cv::countNonZero(region == 0)) / n;
  c.white = double(cv::countNonZero(region >= full)) / n;
  return c;
}

SnrEstimate estimate_snr(const cv::Mat& image, const SnrOptions& options) {
  const Method method = parse_method(options.method);
  if (method == Method::median &&
      (options.median_kernel < 3 || options.median_kernel > 17 || options.median_kernel % 2 == 0)) {
    throw std::invalid_argument("SNR median: kernel size must be odd, 3..17, got " +
                                std::to_string(options.median_kernel));
  }
  const cv::Mat region = checked_region(image, options.roi, "SNR");
  const int min_side = std::max(kMinRegionPx, method == Method::median ? options.median_kernel : 0);
  if (region.cols < min_side || region.rows < min_side) {
    throw std::invalid_argument("SNR: region " + std::to_string(region.cols) + "x" +
                                std::to_string(region.rows) + " is too small (needs at least " +
                                std::to_string(min_side) + "x" + std::to_string(min_side) + ")");
  }
  if (method == Method::median) return median_snr(region, options);

  const cv::Mat m = options.equalize_histogram ? equalize_histogram(region) : region;
  const double total = total_variance(m);
  switch (method) {
    case Method::highpass:
      return structured_snr(m, total);
    case Method::highpass_white: {
      const double nv = noise_var_highpass(m);
      const double nv_y = noise_var_slow_scan(m);
      if (nv_y > kFastScanCorrelationRatio * nv && nv_y > 1e-9 * (total + 1.0)) {
        return make_estimate(total - nv_y, nv_y, "highpass_slow_scan");
      }
      return make_estimate(total - nv, nv, "highpass_white");
    }
    case Method::highpass_slow_scan: {
      const double nv = noise_var_slow_scan(m);
      return make_estimate(total - nv, nv, "highpass_slow_scan");
    }
    case Method::highpass_mad: {
      const double nv = noise_var_highpass_mad(m);
      return make_estimate(total - nv, nv, "highpass_mad");
    }
    case Method::immerkaer: {
      const double nv = noise_var_immerkaer(m);
      return make_estimate(total - nv, nv, "immerkaer");
    }
    case Method::acf_nn: {
      const auto r = acf_slow_scan(m);
      return make_estimate(r[1], r[0] - r[1], "acf_nn");
    }
    case Method::median:
      break;
  }
  throw std::invalid_argument("SNR: unhandled method");
}

}  // namespace semservo::vision
