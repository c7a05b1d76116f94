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
#include "snr_internal.hpp"

namespace semservo::vision {
namespace detail {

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

}  // namespace detail
namespace {

using detail::kBinomial6AxisGain;
using detail::kFastScanCorrelationRatio;
using detail::make_estimate;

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
constexpr double kBinomial6Gain = kBinomial6AxisGain * kBinomial6AxisGain;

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

// The 2-D filter passes white noise with gain 924^2; noise correlated along the fast-scan axis
// is cut by its x part (a 3-tap detector response already reads 17x low), see
// kFastScanCorrelationRatio.
double detail::noise_var_highpass(const cv::Mat& m) {
  const cv::Mat1f r = valid_response(m, binomial_difference6());
  return cv::norm(r, cv::NORM_L2SQR) / double(r.total()) / kBinomial6Gain;
}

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
      return detail::structured_snr(m, total);
    case Method::highpass_white: {
      const double nv = detail::noise_var_highpass(m);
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
