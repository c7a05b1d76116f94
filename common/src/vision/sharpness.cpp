// Sharpness (focus) functions of thesis section 4.1.2 (eq. 4.4-4.17) plus Tenengrad.
//
// Every score is the thesis' sum divided by the number of terms, so a score does not depend on
// the ROI size and cannot overflow; for a fixed ROI this is the thesis' function up to a
// constant factor, which leaves the position of the focus maximum unchanged. Scores are in
// the image's own grey levels (8- or 16-bit). Loops run on row pointers with integer
// accumulators, so they are exact and the compiler can vectorise them.
#include "semservo/vision/sharpness.hpp"

#include <algorithm>
#include <array>
#include <cctype>
#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <type_traits>

#include <opencv2/imgproc.hpp>

namespace semservo::vision {
namespace {

struct NameEntry {
  SharpnessFunction f;
  std::string_view canonical;
};

constexpr std::array<NameEntry, 13> kNames{{
    {SharpnessFunction::threshold_absolute_gradient, "threshold_absolute_gradient"},
    {SharpnessFunction::squared_gradient, "squared_gradient"},
    {SharpnessFunction::modified_laplacian, "modified_laplacian"},
    {SharpnessFunction::brenner, "brenner"},
    {SharpnessFunction::variance, "variance"},
    {SharpnessFunction::normalized_variance, "normalized_variance"},
    {SharpnessFunction::vollath_autocorrelation, "vollath_autocorrelation"},
    {SharpnessFunction::std_correlation, "std_correlation"},
    {SharpnessFunction::wavelet1, "wavelet1"},
    {SharpnessFunction::wavelet2, "wavelet2"},
    {SharpnessFunction::range, "range"},
    {SharpnessFunction::entropy, "entropy"},
    {SharpnessFunction::tenengrad, "tenengrad"},
}};

struct Alias {
  std::string_view name;
  SharpnessFunction f;
};

constexpr std::array<Alias, 24> kAliases{{
    {"absolute_gradient", SharpnessFunction::threshold_absolute_gradient},
    {"abs_gradient", SharpnessFunction::threshold_absolute_gradient},
    {"absgrad", SharpnessFunction::threshold_absolute_gradient},
    {"tag", SharpnessFunction::threshold_absolute_gradient},
    {"sqgrad", SharpnessFunction::squared_gradient},
    {"square_gradient", SharpnessFunction::squared_gradient},
    {"laplacian", SharpnessFunction::modified_laplacian},
    {"ml", SharpnessFunction::modified_laplacian},
    {"var", SharpnessFunction::variance},
    {"nv", SharpnessFunction::normalized_variance},
    {"normalised_variance", SharpnessFunction::normalized_variance},
    {"norm_variance", SharpnessFunction::normalized_variance},
    {"vollath", SharpnessFunction::vollath_autocorrelation},
    {"autocorrelation", SharpnessFunction::vollath_autocorrelation},
    {"autocorr", SharpnessFunction::vollath_autocorrelation},
    {"acf", SharpnessFunction::vollath_autocorrelation},
    {"std", SharpnessFunction::std_correlation},
    {"stdcorr", SharpnessFunction::std_correlation},
    {"std_corr", SharpnessFunction::std_correlation},
    {"w1", SharpnessFunction::wavelet1},
    {"w2", SharpnessFunction::wavelet2},
    {"wavelet_1", SharpnessFunction::wavelet1},
    {"wavelet_2", SharpnessFunction::wavelet2},
    {"sobel", SharpnessFunction::tenengrad},
}};

// Threshold of eq. 4.4/4.5 in 8-bit grey levels; scaled by 257 for 16-bit images. Small
// enough to keep real edges, large enough to drop most single-grey-level quantisation steps.
constexpr int kGradientThreshold8 = 2;

template <class T>
int threshold_for() {
  return sizeof(T) == 1 ? kGradientThreshold8 : kGradientThreshold8 * 257;
}

// Per-row accumulator: 8-bit rows fit 32-bit sums (every term below is at most 20 * 255 or
// 255^2, times at most 16384 columns), which vectorises better; 16-bit rows need 64 bits.
template <class T>
using RowAcc = std::conditional_t<sizeof(T) == 1, std::int32_t, std::int64_t>;

void require_size(const cv::Mat& m, int min_w, int min_h, SharpnessFunction f) {
  if (m.cols < min_w || m.rows < min_h) {
    throw std::invalid_argument("sharpness " + std::string(to_string(f)) + ": region " +
                                std::to_string(m.cols) + "x" + std::to_string(m.rows) +
                                " is too small (needs at least " + std::to_string(min_w) + "x" +
                                std::to_string(min_h) + ")");
  }
}

// eq. 4.4: mean of |I(u,v) - I(u+1,v)| over the differences above the threshold.
template <class T>
double abs_gradient(const cv::Mat& m) {
  const int th = threshold_for<T>();
  std::int64_t sum = 0;
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    RowAcc<T> row = 0;
    for (int u = 0; u + 1 < m.cols; ++u) {
      const int d = std::abs(int(p[u]) - int(p[u + 1]));
      row += d > th ? d : 0;
    }
    sum += row;
  }
  return double(sum) / (double(m.cols - 1) * m.rows);
}

// eq. 4.5: mean of (I(u,v) - I(u+1,v))^2 over the squared differences above threshold^2.
template <class T>
double squared_gradient(const cv::Mat& m) {
  using A = RowAcc<T>;
  const A th = A(threshold_for<T>()) * threshold_for<T>();
  std::int64_t sum = 0;
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    A row = 0;
    for (int u = 0; u + 1 < m.cols; ++u) {
      const A d = A(p[u]) - A(p[u + 1]);
      const A d2 = d * d;
      row += d2 > th ? d2 : 0;
    }
    sum += row;
  }
  return double(sum) / (double(m.cols - 1) * m.rows);
}

// eq. 4.6-4.7: mean |L * I| over interior pixels, L = [-1 -4 -1; -4 20 -4; -1 -4 -1].
template <class T>
double modified_laplacian(const cv::Mat& m) {
  std::int64_t sum = 0;
  for (int v = 1; v + 1 < m.rows; ++v) {
    const T* a = m.ptr<T>(v - 1);
    const T* b = m.ptr<T>(v);
    const T* c = m.ptr<T>(v + 1);
    using A = RowAcc<T>;
    A row = 0;
    for (int u = 1; u + 1 < m.cols; ++u) {
      const A d = 20 * A(b[u]) - 4 * (A(a[u]) + A(c[u]) + A(b[u - 1]) + A(b[u + 1])) -
                  (A(a[u - 1]) + A(a[u + 1]) + A(c[u - 1]) + A(c[u + 1]));
      row += d < 0 ? -d : d;
    }
    sum += row;
  }
  return double(sum) / (double(m.cols - 2) * (m.rows - 2));
}

// eq. 4.8: mean |I(u,v) - I(u+2,v)|.
template <class T>
double brenner(const cv::Mat& m) {
  std::int64_t sum = 0;
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    RowAcc<T> row = 0;
    for (int u = 0; u + 2 < m.cols; ++u) row += std::abs(int(p[u]) - int(p[u + 2]));
    sum += row;
  }
  return double(sum) / (double(m.cols - 2) * m.rows);
}

// eq. 4.12: mean I(u)I(u+1) - mean I(u)I(u+2), both over the same u = 0..M-3 so that a
// brightness change does not add an offset from unequal term counts.
template <class T>
double vollath(const cv::Mat& m) {
  std::int64_t sum = 0;  // exact: the two large sums cancel without rounding
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    using A = RowAcc<T>;
    A row = 0;
    for (int u = 0; u + 2 < m.cols; ++u) row += A(p[u]) * (A(p[u + 1]) - A(p[u + 2]));
    sum += row;
  }
  return double(sum) / (double(m.cols - 2) * m.rows);
}

// eq. 4.13: mean I(u)I(u+1) - mu^2 (the lag-1 autocovariance along a line).
template <class T>
double std_correlation(const cv::Mat& m) {
  std::int64_t prod = 0;
  std::int64_t total = 0;
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    using A = RowAcc<T>;
    A row = 0;
    A rs = 0;
    for (int u = 0; u + 1 < m.cols; ++u) {
      row += A(p[u]) * A(p[u + 1]);
      rs += p[u];
    }
    rs += p[m.cols - 1];
    prod += row;
    total += rs;
  }
  const double mu = double(total) / (double(m.cols) * m.rows);
  return double(prod) / (double(m.cols - 1) * m.rows) - mu * mu;
}

// One-level Haar transform over 2x2 blocks: HL, LH, HH detail coefficients (scaled by 2, i.e.
// the orthonormal coefficients times 2, so integer arithmetic stays exact).
template <class T, class Fn>
void haar_details(const cv::Mat& m, Fn&& fn) {
  for (int v = 0; v + 1 < m.rows; v += 2) {
    const T* r0 = m.ptr<T>(v);
    const T* r1 = m.ptr<T>(v + 1);
    for (int u = 0; u + 1 < m.cols; u += 2) {
      const int a = r0[u], b = r0[u + 1], c = r1[u], d = r1[u + 1];
      fn(std::abs(a - b + c - d), std::abs(a + b - c - d), std::abs(a - b - c + d));
    }
  }
}

// eq. 4.14: mean over blocks of |W_HL| + |W_LH| + |W_HH| (orthonormal Haar).
template <class T>
double wavelet1(const cv::Mat& m) {
  std::int64_t sum = 0;
  haar_details<T>(m, [&](int hl, int lh, int hh) { sum += hl + lh + hh; });
  const double n = double(m.cols / 2) * (m.rows / 2);
  return 0.5 * double(sum) / n;
}

// eq. 4.15: sum over the three detail bands of the variance of |W|.
template <class T>
double wavelet2(const cv::Mat& m) {
  std::array<std::int64_t, 3> s{};
  std::array<std::int64_t, 3> s2{};
  haar_details<T>(m, [&](int hl, int lh, int hh) {
    s[0] += hl;
    s[1] += lh;
    s[2] += hh;
    s2[0] += std::int64_t(hl) * hl;
    s2[1] += std::int64_t(lh) * lh;
    s2[2] += std::int64_t(hh) * hh;
  });
  const double n = double(m.cols / 2) * (m.rows / 2);
  double total = 0;
  for (int k = 0; k < 3; ++k) {
    const double mean = double(s[k]) / n;
    total += std::max(0.0, double(s2[k]) / n - mean * mean);
  }
  return 0.25 * total;  // coefficients were scaled by 2
}

// Sobel gradient energy: mean of Gx^2 + Gy^2 over interior pixels.
template <class T>
double tenengrad(const cv::Mat& m) {
  double sum = 0;
  for (int v = 1; v + 1 < m.rows; ++v) {
    const T* a = m.ptr<T>(v - 1);
    const T* b = m.ptr<T>(v);
    const T* c = m.ptr<T>(v + 1);
    std::int64_t row = 0;
    for (int u = 1; u + 1 < m.cols; ++u) {
      const std::int64_t gx = (std::int64_t(a[u + 1]) + 2 * b[u + 1] + c[u + 1]) -
                              (std::int64_t(a[u - 1]) + 2 * b[u - 1] + c[u - 1]);
      const std::int64_t gy = (std::int64_t(c[u - 1]) + 2 * c[u] + c[u + 1]) -
                              (std::int64_t(a[u - 1]) + 2 * a[u] + a[u + 1]);
      row += gx * gx + gy * gy;
    }
    sum += double(row);
  }
  return sum / (double(m.cols - 2) * (m.rows - 2));
}

// eq. 4.9-4.11. OpenCV's meanStdDev is fast on 8-bit but slow on 16-bit, so 16-bit images
// take an exact integer loop.
void mean_variance(const cv::Mat& m, double& mean, double& variance) {
  if (m.depth() == CV_8U) {
    cv::Scalar mu, sd;
    cv::meanStdDev(m, mu, sd);
    mean = mu[0];
    variance = sd[0] * sd[0];
    return;
  }
  std::uint64_t s = 0;
  std::uint64_t s2 = 0;
  for (int v = 0; v < m.rows; ++v) {
    const auto* p = m.ptr<std::uint16_t>(v);
    std::uint64_t rs = 0;
    std::uint64_t rs2 = 0;
    for (int u = 0; u < m.cols; ++u) {
      rs += p[u];
      rs2 += std::uint64_t(p[u]) * p[u];
    }
    s += rs;
    s2 += rs2;
  }
  const double n = double(m.total());
  mean = double(s) / n;
  variance = std::max(0.0, double(s2) / n - mean * mean);
}

// eq. 4.16 (max - min grey level present) and 4.17 (Shannon entropy of the histogram, bits;
// the thesis prints sum p log2 p, whose negative is the entropy that grows with detail).
double range(const cv::Mat& m) {
  double lo = 0, hi = 0;
  cv::minMaxLoc(m, &lo, &hi);
  return hi - lo;
}

template <class T>
double entropy(const cv::Mat& m) {
  std::vector<std::uint32_t> hist(sizeof(T) == 1 ? 256 : 65536, 0);
  for (int v = 0; v < m.rows; ++v) {
    const T* p = m.ptr<T>(v);
    for (int u = 0; u < m.cols; ++u) ++hist[p[u]];
  }
  const double n = double(m.cols) * m.rows;
  double h = 0;
  for (std::uint32_t c : hist) {
    if (c == 0) continue;
    const double p = c / n;
    h -= p * std::log2(p);
  }
  return h;
}

template <class T>
double dispatch(const cv::Mat& m, SharpnessFunction f) {
  switch (f) {
    case SharpnessFunction::threshold_absolute_gradient:
      require_size(m, 2, 1, f);
      return abs_gradient<T>(m);
    case SharpnessFunction::squared_gradient:
      require_size(m, 2, 1, f);
      return squared_gradient<T>(m);
    case SharpnessFunction::modified_laplacian:
      require_size(m, 3, 3, f);
      return modified_laplacian<T>(m);
    case SharpnessFunction::brenner:
      require_size(m, 3, 1, f);
      return brenner<T>(m);
    case SharpnessFunction::variance: {
      double mu = 0, var = 0;
      mean_variance(m, mu, var);
      return var;
    }
    case SharpnessFunction::normalized_variance: {
      double mu = 0, var = 0;
      mean_variance(m, mu, var);
      return mu > 0 ? var / mu : 0.0;  // mu == 0 only for an all-zero region: variance 0 too
    }
    case SharpnessFunction::vollath_autocorrelation:
      require_size(m, 3, 1, f);
      return vollath<T>(m);
    case SharpnessFunction::std_correlation:
      require_size(m, 2, 1, f);
      return std_correlation<T>(m);
    case SharpnessFunction::wavelet1:
      require_size(m, 2, 2, f);
      return wavelet1<T>(m);
    case SharpnessFunction::wavelet2:
      require_size(m, 2, 2, f);
      return wavelet2<T>(m);
    case SharpnessFunction::range:
      return range(m);
    case SharpnessFunction::entropy:
      return entropy<T>(m);
    case SharpnessFunction::tenengrad:
      require_size(m, 3, 3, f);
      return tenengrad<T>(m);
  }
  throw std::invalid_argument("sharpness: unknown function");
}

std::string normalise_name(std::string_view name) {
  std::string s;
  s.reserve(name.size());
  for (char c : name) {
    if (c == '-' || c == ' ') c = '_';
    s.push_back(static_cast<char>(std::tolower(static_cast<unsigned char>(c))));
  }
  return s;
}

}  // namespace

const std::vector<SharpnessFunction>& all_sharpness_functions() {
  // Never destroyed: task threads may still score frames while the process exits.
  static const std::vector<SharpnessFunction>* const all = [] {
    auto* v = new std::vector<SharpnessFunction>;
    for (const auto& e : kNames) v->push_back(e.f);
    return v;
  }();
  return *all;
}

std::string_view to_string(SharpnessFunction f) {
  for (const auto& e : kNames) {
    if (e.f == f) return e.canonical;
  }
  return "unknown";
}

std::optional<SharpnessFunction> parse_sharpness_function(std::string_view name) {
  const std::string s = normalise_name(name);
  for (const auto& e : kNames) {
    if (e.canonical == s) return e.f;
  }
  for (const auto& a : kAliases) {
    if (a.name == s) return a.f;
  }
  return std::nullopt;
}

cv::Mat checked_region(const cv::Mat& image, cv::Rect roi, std::string_view what) {
  if (image.empty()) throw std::invalid_argument(std::string(what) + ": empty image");
  if (image.type() != CV_8UC1 && image.type() != CV_16UC1) {
    throw std::invalid_argument(std::string(what) +
                                ": image must be 8- or 16-bit single-channel, got type " +
                                std::to_string(image.type()));
  }
  if (roi == cv::Rect()) return image;
  if (roi.width <= 0 || roi.height <= 0 || roi.x < 0 || roi.y < 0 ||
      roi.x + roi.width > image.cols || roi.y + roi.height > image.rows) {
    throw std::invalid_argument(
        std::string(what) + ": ROI " + std::to_string(roi.x) + "," + std::to_string(roi.y) + "," +
        std::to_string(roi.width) + "," + std::to_string(roi.height) + " is empty or outside the " +
        std::to_string(image.cols) + "x" + std::to_string(image.rows) + " image");
  }
  return image(roi);
}

double sharpness(const cv::Mat& image, SharpnessFunction f, cv::Rect roi) {
  const cv::Mat m = checked_region(image, roi, "sharpness");
  const double s =
      m.depth() == CV_8U ? dispatch<std::uint8_t>(m, f) : dispatch<std::uint16_t>(m, f);
  return std::isfinite(s) ? s : 0.0;
}

}  // namespace semservo::vision
