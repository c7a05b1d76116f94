// Line-offset/gain correction (destriping); see destripe.hpp for the model and its limits.
#include "semservo/vision/destripe.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

namespace semservo::vision {
namespace {

constexpr int kMinRows = 3;
constexpr int kMinCols = 8;
constexpr double kMadToSd = 1.4826;
constexpr double kHuberC = 1.345;  // 95 % efficiency on Gaussian noise
constexpr double kTukeyC = 4.685;  // likewise, and zero weight beyond
constexpr int kTukeyRounds = 2;    // after one Huber round
constexpr double kEdgeC = 2;       // edge weight 1/2 at a change of 2 noise sd across the window
constexpr double kMinGain = 0.25;
constexpr double kLevelPrior = 0.05;  // pseudo-pixels (share of a row) of "no level change"
// Gains and offsets smoother across rows than this (Gaussian sigma, rows) are taken out: the
// reference follows them. It keeps about 98 % of the variance of independent row terms.
constexpr double kSmoothRows = 16;

void check(const cv::Mat& image, const DestripeOptions& o) {
  if (image.empty()) throw std::invalid_argument("destripe: empty image");
  if (image.type() != CV_8UC1 && image.type() != CV_16UC1 && image.type() != CV_32FC1) {
    throw std::invalid_argument("destripe: unsupported image type " +
                                cv::typeToString(image.type()) +
                                " (only single-channel 8-bit, 16-bit or 32-bit float)");
  }
  if (image.type() == CV_32FC1 && !cv::checkRange(image)) {
    throw std::invalid_argument("destripe: image has NaN or infinite pixels");
  }
  if (image.rows < kMinRows || image.cols < kMinCols) {
    throw std::invalid_argument("destripe: image is " + std::to_string(image.cols) + " x " +
                                std::to_string(image.rows) + " px; needs at least " +
                                std::to_string(kMinCols) + " columns and " +
                                std::to_string(kMinRows) + " rows");
  }
  if (o.reference_rows < 1) {
    throw std::invalid_argument("destripe: reference_rows must be >= 1, got " +
                                std::to_string(o.reference_rows));
  }
  if (o.iterations < 1) {
    throw std::invalid_argument("destripe: iterations must be >= 1, got " +
                                std::to_string(o.iterations));
  }
  if (o.smooth_px < 1 || o.smooth_px % 2 == 0) {
    throw std::invalid_argument("destripe: smooth_px must be odd and >= 1, got " +
                                std::to_string(o.smooth_px));
  }
  if (!(o.gain_prior_sd > 0) || !std::isfinite(o.gain_prior_sd)) {
    throw std::invalid_argument("destripe: gain_prior_sd must be > 0, got " +
                                std::to_string(o.gain_prior_sd));
  }
}

/// Column-wise median of rows y-k..y+k; within k rows of the top or bottom the window shrinks
/// symmetrically (a symmetric median keeps a monotone profile, such as a blurred edge, exactly;
/// the first and last rows are their own reference and stay as they are).
cv::Mat1f across_row_median(const cv::Mat1f& j, int k) {
  cv::Mat1f out(j.size());
  std::vector<float> v(static_cast<std::size_t>(2 * k + 1));
  for (int y = 0; y < j.rows; ++y) {
    const int m = std::min({k, y, j.rows - 1 - y});
    const auto n = static_cast<std::ptrdiff_t>(2 * m + 1);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < j.cols; ++x) {
      for (int i = -m; i <= m; ++i) v[static_cast<std::size_t>(i + m)] = j(y + i, x);
      std::nth_element(v.begin(), v.begin() + m, v.begin() + n);
      o[x] = v[static_cast<std::size_t>(m)];
    }
  }
  return out;
}

/// |m(y+j) - m(y-j)| with j = min(k, y, rows-1-y): how much the specimen changes across the
/// window of the median.
cv::Mat1f window_change(const cv::Mat1f& m, int k) {
  cv::Mat1f v(m.size());
  for (int y = 0; y < m.rows; ++y) {
    const int j = std::min({k, y, m.rows - 1 - y});
    cv::absdiff(m.row(y + j), m.row(y - j), v.row(y));
  }
  return v;
}

cv::Mat1f smooth_along_x(const cv::Mat1f& m, int w) {
  if (w <= 1) return m;
  cv::Mat1f out;
  cv::blur(m, out, cv::Size(w, 1), cv::Point(-1, -1), cv::BORDER_REFLECT);
  return out;
}

struct LineFit {
  double gain = 1, offset = 0;
};

/// One row's robust fit raw = gain * ref + offset by iteratively reweighted least squares.
class RowFitter {
 public:
  RowFitter(int n, const DestripeOptions& o, double scale_floor)
      : o_(o), floor_(scale_floor), res_(n), abs_(n), w_(n) {}

  /// `a` the raw row and `r` its reference (both smoothed along x), `v` the reference's change
  /// across its window (a specimen edge along the line), `f` the last round's fit.
  LineFit fit(const float* a, const float* r, const float* v, LineFit f) {
    for (int round = 0; round <= kTukeyRounds; ++round) {
      const double s = residual_scale(a, r, f);
      if (round == 0 || !tukey_weights(s)) huber_weights(s);
      edge_weights(v, s);
      f = weighted_fit(a, r, s);
    }
    return f;
  }

 private:
  double residual_scale(const float* a, const float* r, const LineFit& f) {
    for (std::size_t i = 0; i < res_.size(); ++i) {
      res_[i] = a[i] - (f.gain * r[i] + f.offset);
      abs_[i] = std::abs(res_[i]);
    }
    auto mid = abs_.begin() + static_cast<std::ptrdiff_t>(abs_.size() / 2);
    std::nth_element(abs_.begin(), mid, abs_.end());
    return std::max(kMadToSd * *mid, floor_);
  }

  void huber_weights(double s) {
    for (std::size_t i = 0; i < res_.size(); ++i) {
      const double u = std::abs(res_[i]) / (kHuberC * s);
      w_[i] = u <= 1 ? 1.0 : 1.0 / u;
    }
  }

  /// False (weights unusable) when fewer than half the pixels keep any weight.
  bool tukey_weights(double s) {
    double sum = 0;
    for (std::size_t i = 0; i < res_.size(); ++i) {
      const double u = res_[i] / (kTukeyC * s);
      w_[i] = std::abs(u) < 1 ? (1 - u * u) * (1 - u * u) : 0.0;
      sum += w_[i] > 0 ? 1 : 0;
    }
    return sum >= 0.5 * static_cast<double>(res_.size());
  }

  /// Near an edge along the line the median is an order statistic off the local centre (biased
  /// by the texture's spread), so pixels whose window spans a change well above the noise
  /// weigh little there.
  void edge_weights(const float* v, double s) {
    for (std::size_t i = 0; i < w_.size(); ++i) {
      const double u = v[i] / (kEdgeC * s);
      w_[i] /= 1 + u * u;
    }
  }

  /// Weighted least squares with ridges: (g - 1)^2 s^2 / prior_sd^2 on the gain (the MAP fit
  /// under a Gaussian prior; smoothing along x leaves about n / smooth_px independent pixels),
  /// and kLevelPrior * n pseudo-pixels of no level change, which only rows that lost most of
  /// their weight (along an edge) feel: they stay as they are rather than take a biased fit.
  LineFit weighted_fit(const float* a, const float* r, double s) const {
    double sw = 0, sa = 0, sr = 0;
    for (std::size_t i = 0; i < w_.size(); ++i) {
      sw += w_[i];
      sa += w_[i] * a[i];
      sr += w_[i] * r[i];
    }
    LineFit f;
    if (sw <= 0) return f;
    const double ma = sa / sw, mr = sr / sw;
    if (o_.fit_gain) {
      double sar = 0, srr = 0;
      for (std::size_t i = 0; i < w_.size(); ++i) {
        sar += w_[i] * (a[i] - ma) * (r[i] - mr);
        srr += w_[i] * (r[i] - mr) * (r[i] - mr);
      }
      const double lambda = o_.smooth_px * s * s / (o_.gain_prior_sd * o_.gain_prior_sd);
      // Bounded so that a row that looks inverted cannot divide by ~0 in the correction.
      f.gain = std::clamp((sar + lambda) / (srr + lambda), kMinGain, 1 / kMinGain);
    }
    const double shift = sw * (ma - mr) / (sw + kLevelPrior * static_cast<double>(w_.size()));
    f.offset = mr + shift - f.gain * mr;
    return f;
  }

  const DestripeOptions& o_;
  double floor_;
  std::vector<double> res_, abs_, w_;
};

/// (raw - offset) / gain row by row.
cv::Mat1f corrected(const cv::Mat1f& raw, const std::vector<LineFit>& fits) {
  cv::Mat1f j(raw.size());
  for (int y = 0; y < raw.rows; ++y) {
    const auto& f = fits[static_cast<std::size_t>(y)];
    const float* a = raw.ptr<float>(y);
    float* o = j.ptr<float>(y);
    for (int x = 0; x < raw.cols; ++x) o[x] = static_cast<float>((a[x] - f.offset) / f.gain);
  }
  return j;
}

/// Removes what is smooth across rows from the gains and offsets: the reference follows it, so
/// it is not observable, and without this it random-walks from one round to the next.
void keep_row_to_row(std::vector<LineFit>& fits, double sigma_rows) {
  const int n = static_cast<int>(fits.size());
  cv::Mat1d g(n, 1), o(n, 1);
  for (int y = 0; y < n; ++y) {
    g(y) = fits[y].gain;
    o(y) = fits[y].offset;
  }
  cv::Mat1d gl, ol;
  cv::GaussianBlur(g, gl, cv::Size(1, 0), 0, sigma_rows, cv::BORDER_REFLECT);
  cv::GaussianBlur(o, ol, cv::Size(1, 0), 0, sigma_rows, cv::BORDER_REFLECT);
  for (int y = 0; y < n; ++y) {
    fits[y].gain = g(y) - gl(y) + 1;
    fits[y].offset = o(y) - ol(y);
  }
}

double std_of(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0];
}

/// The figures of what was removed, from the delivered (rounded, clipped) image.
void summarise(const cv::Mat1f& raw, DestripeResult& r) {
  cv::Mat1f out;
  r.image.convertTo(out, CV_32F);
  const cv::Mat1f diff = raw - out;
  cv::Mat1f row_mean, row_abs;
  cv::reduce(diff, row_mean, 1, cv::REDUCE_AVG, CV_32F);
  cv::reduce(cv::abs(diff), row_abs, 1, cv::REDUCE_AVG, CV_32F);
  r.stripe_std = std_of(row_mean);
  r.rows_corrected = cv::countNonZero(row_abs >= 0.5f);
  double lo = 0, hi = 0;
  cv::minMaxLoc(diff, &lo, &hi);
  r.max_abs_change = std::max(std::abs(lo), std::abs(hi));
}

}  // namespace

DestripeResult destripe(const cv::Mat& image, const DestripeOptions& options) {
  check(image, options);
  cv::Mat1f raw;
  image.convertTo(raw, CV_32F);
  const cv::Mat1f raw_s = smooth_along_x(raw, options.smooth_px);
  RowFitter fitter(raw.cols, options, 1e-3 * std_of(raw) + 1e-6);
  std::vector<LineFit> fits(static_cast<std::size_t>(raw.rows));
  cv::Mat1f j = raw;
  for (int it = 0; it < options.iterations; ++it) {
    const cv::Mat1f ref =
        smooth_along_x(across_row_median(j, options.reference_rows), options.smooth_px);
    const cv::Mat1f change =
        window_change(smooth_along_x(j, options.smooth_px), options.reference_rows);
    for (int y = 0; y < raw.rows; ++y) {
      auto& f = fits[static_cast<std::size_t>(y)];
      f = fitter.fit(raw_s.ptr<float>(y), ref.ptr<float>(y), change.ptr<float>(y), f);
    }
    keep_row_to_row(fits, kSmoothRows);
    j = corrected(raw, fits);
  }
  // Keep the input's mean: raw = g (j + d) + o - g d.
  const double d = cv::mean(raw)[0] - cv::mean(j)[0];
  j += d;
  DestripeResult r;
  for (const auto& f : fits) {
    r.gain.push_back(f.gain);
    r.offset.push_back(f.offset - f.gain * d);
  }
  j.convertTo(r.image, image.type());  // rounds and saturates 8/16-bit
  summarise(raw, r);
  return r;
}

}  // namespace semservo::vision
