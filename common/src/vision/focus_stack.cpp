#include "semservo/vision/focus_stack.hpp"

#include "semservo/vision/depth_from_focus.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <stdexcept>
#include <string>
#include <utility>

#include <opencv2/imgproc.hpp>

namespace semservo::vision {

namespace {

void check_stack(const std::vector<cv::Mat>& images, const char* what) {
  if (images.empty()) throw std::invalid_argument(std::string(what) + ": the focus stack is empty");
  const cv::Size size = images.front().size();
  for (std::size_t k = 0; k < images.size(); ++k) {
    const cv::Mat& im = images[k];
    if (im.empty())
      throw std::invalid_argument(std::string(what) + ": image " + std::to_string(k) + " is empty");
    if (im.type() != CV_8UC1 && im.type() != CV_16UC1)
      throw std::invalid_argument(std::string(what) + ": image " + std::to_string(k) +
                                  " is not 8- or 16-bit single-channel");
    if (im.depth() != images.front().depth())
      throw std::invalid_argument(std::string(what) + ": image " + std::to_string(k) + " is " +
                                  (im.depth() == CV_8U ? "8" : "16") + "-bit, the first is " +
                                  (images.front().depth() == CV_8U ? "8" : "16") +
                                  "-bit (sharpness is not comparable across bit depths)");
    if (im.size() != size)
      throw std::invalid_argument(std::string(what) + ": image " + std::to_string(k) + " is " +
                                  std::to_string(im.cols) + "x" + std::to_string(im.rows) +
                                  ", the first is " + std::to_string(size.width) + "x" +
                                  std::to_string(size.height));
  }
}

/// Linear interpolation of a per-image quantity at a fractional index.
double at_fractional_index(const std::vector<double>& v, double index) {
  if (index <= 0) return v.front();
  const double last = static_cast<double>(v.size() - 1);
  if (index >= last) return v.back();
  const auto k = static_cast<std::size_t>(std::floor(index));
  const double t = index - static_cast<double>(k);
  return v[k] * (1 - t) + v[k + 1] * t;
}

/// Median squared distance, through the stack, between the profiles of pixels `offset` rows
/// apart (sampled every 3 px): the scale of profile differences on one surface, mostly noise.
double median_profile_distance(const std::vector<cv::Mat>& profile, int offset) {
  const int rows = profile.front().rows, cols = profile.front().cols;
  std::vector<float> d2;
  for (int r = 0; r + offset < rows; r += 3)
    for (int c = 0; c < cols; c += 3) {
      double s2 = 0;
      for (const auto& p : profile) {
        const double d = p.at<float>(r, c) - p.at<float>(r + offset, c);
        s2 += d * d;
      }
      d2.push_back(static_cast<float>(s2));
    }
  if (d2.empty()) return 1;
  std::nth_element(d2.begin(), d2.begin() + static_cast<std::ptrdiff_t>(d2.size() / 2), d2.end());
  return std::max(1e-6, static_cast<double>(d2[d2.size() / 2]));
}

/// Edge-aware average of every focus measure map over a side x side window: neighbour q of p
/// weighs exp(-|m(q) - m(p)|^2 / (2 s^2)) with m the vector of local means through the stack.
std::vector<cv::Mat> guided_aggregate(const std::vector<cv::Mat>& measure,
                                      const std::vector<cv::Mat>& stack, int side, int guide_window,
                                      double guide_scale) {
  const int depth = static_cast<int>(stack.size());
  const int rows = stack.front().rows, cols = stack.front().cols, R = side / 2;
  std::vector<cv::Mat> guide(stack.size()), gpad(stack.size()), mpad(stack.size());
  for (int k = 0; k < depth; ++k) {
    cv::boxFilter(stack[k], guide[k], CV_32F, cv::Size(guide_window, guide_window),
                  cv::Point(-1, -1), true, cv::BORDER_REFLECT);
    cv::copyMakeBorder(guide[k], gpad[k], R, R, R, R, cv::BORDER_REFLECT);
    cv::copyMakeBorder(measure[k], mpad[k], R, R, R, R, cv::BORDER_REFLECT);
  }
  // s^2: median squared guide distance between pixels one guide window apart (independent
  // means; mostly noise, since most neighbourhoods lie on one surface).
  const double inv = -1.0 / (2.0 * median_profile_distance(guide, guide_window) * guide_scale);
  std::vector<cv::Mat> acc(stack.size());
  for (auto& a : acc) a = cv::Mat::zeros(rows, cols, CV_32F);
  cv::Mat wsum = cv::Mat::zeros(rows, cols, CV_32F), dist(rows, cols, CV_32F), diff, w;
  for (int dy = -R; dy <= R; ++dy)
    for (int dx = -R; dx <= R; ++dx) {
      const cv::Rect shifted(R + dx, R + dy, cols, rows);
      dist.setTo(0);
      for (int k = 0; k < depth; ++k) {
        cv::subtract(gpad[k](shifted), guide[k], diff);
        cv::accumulateSquare(diff, dist);
      }
      dist.convertTo(w, CV_32F, inv);
      cv::exp(w, w);
      wsum += w;
      for (int k = 0; k < depth; ++k) cv::accumulateProduct(mpad[k](shifted), w, acc[k]);
    }
  for (auto& a : acc) cv::divide(a, wsum, a);
  return acc;
}

/// Re-decides the index of every pixel within `band` px of a jump of more than `jump` steps in
/// `index`: the weighted median of the indices of the pixels within `radius` that lie outside
/// every such band, each weighing exp(-|g(q) - g(p)|^2 / (2 s^2)) with g(p) the pixel's own
/// brightness (3 x 3 mean) through the stack and s^2 the stack's median squared distance between
/// pixels 5 px apart. Near a height step every focus window mixes both surfaces, so which side
/// wins there says little; the brightness through the stack does say it (a surface at another
/// height brightens and blurs differently), sharply, pixel by pixel.
cv::Mat snap_index_to_edges(const cv::Mat& index, const std::vector<cv::Mat>& stack, int radius,
                            int band, float jump) {
  const int depth = static_cast<int>(stack.size());
  const int rows = index.rows, cols = index.cols;
  cv::Mat lo, hi;
  const cv::Mat square = cv::getStructuringElement(cv::MORPH_RECT, {2 * band + 1, 2 * band + 1});
  cv::erode(index, lo, square, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
  cv::dilate(index, hi, square, cv::Point(-1, -1), 1, cv::BORDER_REPLICATE);
  const cv::Mat in_band = (hi - lo) > jump;
  if (cv::countNonZero(in_band) == 0) return index;
  std::vector<cv::Mat> g(stack.size());
  for (int k = 0; k < depth; ++k)
    cv::boxFilter(stack[k], g[k], CV_32F, cv::Size(3, 3), cv::Point(-1, -1), true,
                  cv::BORDER_REFLECT);
  const double inv = -1.0 / (2.0 * median_profile_distance(g, 5));
  cv::Mat out = index.clone();
  std::vector<std::pair<float, double>> votes;  // (index, weight)
  std::vector<float> gp(stack.size());
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) {
      if (!in_band.at<std::uint8_t>(r, c)) continue;
      for (int k = 0; k < depth; ++k) gp[k] = g[k].at<float>(r, c);
      votes.clear();
      double wsum = 0;
      for (int y = std::max(0, r - radius); y <= std::min(rows - 1, r + radius); ++y)
        for (int x = std::max(0, c - radius); x <= std::min(cols - 1, c + radius); ++x) {
          if (in_band.at<std::uint8_t>(y, x)) continue;
          double s2 = 0;
          for (int k = 0; k < depth; ++k) {
            const double d = g[k].at<float>(y, x) - gp[k];
            s2 += d * d;
          }
          const double w = std::exp(s2 * inv);
          votes.emplace_back(index.at<float>(y, x), w);
          wsum += w;
        }
      if (!(wsum > 0)) continue;  // no pixel off the band within reach: keep the measure's index
      std::sort(votes.begin(), votes.end());
      double acc = 0;
      for (const auto& [v, w] : votes) {
        acc += w;
        if (acc >= 0.5 * wsum) {
          out.at<float>(r, c) = v;
          break;
        }
      }
    }
  return out;
}

}  // namespace

double interpolate_peak_offset(double s_minus, double s_0, double s_plus,
                               PeakInterpolation method) {
  if (method == PeakInterpolation::none) return 0;
  double a = s_minus, b = s_0, c = s_plus;
  if (method == PeakInterpolation::gaussian) {
    if (a > 0 && b > 0 && c > 0) {
      a = std::log(a);
      b = std::log(b);
      c = std::log(c);
    }
  }
  const double denom = a - 2 * b + c;
  if (!(denom < 0)) return 0;  // flat or not a maximum: stay on the sample
  const double offset = 0.5 * (a - c) / denom;
  return std::clamp(offset, -0.5, 0.5);
}

FocusStackScores score_focus_stack(const std::vector<cv::Mat>& images, SharpnessFunction f,
                                   cv::Rect roi, PeakInterpolation interpolation) {
  check_stack(images, "score_focus_stack");
  FocusStackScores out;
  out.scores.reserve(images.size());
  for (const cv::Mat& im : images) out.scores.push_back(sharpness(im, f, roi));
  const auto it = std::max_element(out.scores.begin(), out.scores.end());
  out.best_index = static_cast<int>(it - out.scores.begin());
  out.best_index_interpolated = out.best_index;
  const auto k = static_cast<std::size_t>(out.best_index);
  if (k > 0 && k + 1 < out.scores.size())
    out.best_index_interpolated +=
        interpolate_peak_offset(out.scores[k - 1], out.scores[k], out.scores[k + 1], interpolation);
  return out;
}

cv::Mat local_normalized_variance(const cv::Mat& image, int n) {
  if (image.empty()) throw std::invalid_argument("local_normalized_variance: empty image");
  if (image.channels() != 1)
    throw std::invalid_argument("local_normalized_variance: image must be single-channel");
  if (n < 3 || n % 2 == 0)
    throw std::invalid_argument("local_normalized_variance: window " + std::to_string(n) +
                                " must be odd and >= 3");
  // Double precision: E[I^2] - E[I]^2 cancels badly in float for 16-bit images.
  cv::Mat x, mean, mean_sq;
  image.convertTo(x, CV_64F);
  const cv::Size k(n, n);
  cv::boxFilter(x, mean, CV_64F, k, cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  cv::boxFilter(x.mul(x), mean_sq, CV_64F, k, cv::Point(-1, -1), true, cv::BORDER_REFLECT);
  cv::Mat out(image.size(), CV_32FC1);
  for (int r = 0; r < image.rows; ++r) {
    const double* m = mean.ptr<double>(r);
    const double* m2 = mean_sq.ptr<double>(r);
    float* o = out.ptr<float>(r);
    for (int c = 0; c < image.cols; ++c) {
      const double var = std::max(0.0, m2[c] - m[c] * m[c]);
      o[c] = m[c] > 1e-9 ? static_cast<float>(var / m[c]) : 0.f;  // eq. 4.25
    }
  }
  return out;
}

namespace {

void check_shape_from_focus_inputs(const std::vector<cv::Mat>& stack,
                                   const std::vector<double>& wd_um,
                                   const ShapeFromFocusOptions& options) {
  check_stack(stack, "shape_from_focus");
  if (stack.size() < 3)
    throw std::invalid_argument("shape_from_focus: needs at least 3 images, got " +
                                std::to_string(stack.size()));
  if (wd_um.size() != stack.size())
    throw std::invalid_argument("shape_from_focus: " + std::to_string(wd_um.size()) +
                                " working distances for " + std::to_string(stack.size()) +
                                " images");
  for (double w : wd_um)
    if (!std::isfinite(w)) throw std::invalid_argument("shape_from_focus: a WD is not finite");
  if (options.aggregate_window < 0 ||
      (options.aggregate_window > 0 && options.aggregate_window % 2 == 0))
    throw std::invalid_argument("shape_from_focus: aggregate window " +
                                std::to_string(options.aggregate_window) +
                                " must be 0 (auto) or odd");
  if (options.guide_window < 1 || options.guide_window % 2 == 0)
    throw std::invalid_argument("shape_from_focus: guide window " +
                                std::to_string(options.guide_window) + " must be odd and >= 1");
  if (options.edge_snap_px > 64)
    throw std::invalid_argument("shape_from_focus: edge snap radius " +
                                std::to_string(options.edge_snap_px) +
                                " px must be at most 64 (< 0 auto, 0 off)");
  if (!(options.edge_scale_steps >= 0) || !std::isfinite(options.edge_scale_steps))
    throw std::invalid_argument("shape_from_focus: edge scale must be >= 0 steps");
  if (options.median_kernel != 0 && options.median_kernel != 3 && options.median_kernel != 5)
    throw std::invalid_argument("shape_from_focus: median kernel must be 0, 3 or 5");
}

/// The local normalised variance of every image, aggregated (eq. 4.25); `aggregate` is the
/// window used (1: none).
std::vector<cv::Mat> focus_measure(const std::vector<cv::Mat>& stack,
                                   const ShapeFromFocusOptions& options, int& aggregate) {
  std::vector<cv::Mat> lnv;
  lnv.reserve(stack.size());
  for (const cv::Mat& im : stack) lnv.push_back(local_normalized_variance(im, options.window));
  // Auto aggregation: 15 x 15, edge-aware. Per pixel the measure rests on the noise of a few
  // pixels: on the simulated SEM at 300x even a slow scan (256 x 256, 10 us; the best frame of
  // the 15 x 15 average 2.6x the stack mean, 1.3 at 512 x 512, 360 ns) left plain stage pixels
  // peaking 1-6 steps off (2 WD steps RMS per pixel, 0.8 averaged). Only a clean synthetic
  // texture did better per pixel (114 against 129 um RMS with a 300 um step).
  auto box = [](std::vector<cv::Mat> v, int side) {
    for (cv::Mat& m : v) {
      cv::Mat out;
      cv::boxFilter(m, out, -1, cv::Size(side, side), cv::Point(-1, -1), true, cv::BORDER_REFLECT);
      m = out;
    }
    return v;
  };
  auto aggregate_with = [&](const std::vector<cv::Mat>& v, int side) {
    return options.guided_aggregation
               ? guided_aggregate(v, stack, side, options.guide_window, options.guide_scale)
               : box(v, side);
  };
  aggregate = options.aggregate_window == 0 ? 15 : options.aggregate_window;
  if (aggregate > 1) lnv = aggregate_with(lnv, aggregate);
  return lnv;
}

/// Per pixel: the index of the sharpest image (interpolated), whether its peak stands out, and
/// the all-in-focus texture.
void pick_sharpest(const std::vector<cv::Mat>& lnv, const std::vector<cv::Mat>& stack,
                   const ShapeFromFocusOptions& options, ShapeFromFocusResult& res) {
  const int rows = res.index_map.rows, cols = res.index_map.cols;
  const int depth = static_cast<int>(stack.size());
  std::vector<const float*> row_ptr(stack.size());
  for (int r = 0; r < rows; ++r) {
    for (int k = 0; k < depth; ++k) row_ptr[k] = lnv[k].ptr<float>(r);
    float* idx = res.index_map.ptr<float>(r);
    std::uint8_t* ok = res.valid.ptr<std::uint8_t>(r);
    std::uint8_t* aif = res.all_in_focus.ptr<std::uint8_t>(r);
    for (int c = 0; c < cols; ++c) {
      int best = 0;
      double best_v = row_ptr[0][c], sum = 0;
      for (int k = 0; k < depth; ++k) {
        const double v = row_ptr[k][c];
        sum += v;
        if (v > best_v) {
          best_v = v;
          best = k;
        }
      }
      const double mean = sum / depth;
      double index = best;
      if (best > 0 && best + 1 < depth)
        index += interpolate_peak_offset(row_ptr[best - 1][c], best_v, row_ptr[best + 1][c],
                                         options.interpolation);
      idx[c] = static_cast<float>(index);
      ok[c] = (best_v > 0 && best_v >= options.min_peak_ratio * mean) ? 255 : 0;
      const cv::Mat& src = stack[best];
      aif[c] = src.type() == CV_8UC1 ? src.at<std::uint8_t>(r, c)
                                     : static_cast<std::uint8_t>(src.at<std::uint16_t>(r, c) >> 8);
    }
  }
}

/// Moves the index of pixels near a height step to the side they belong to: snapped to the
/// edges of the images, or the nearer object eroded.
void fix_index_at_edges(const std::vector<cv::Mat>& stack, const std::vector<double>& wd_um,
                        const ShapeFromFocusOptions& options, int aggregate,
                        ShapeFromFocusResult& res) {
  const int snap = options.edge_snap_px >= 0 ? options.edge_snap_px : (aggregate > 1 ? 12 : 0);
  if (snap > 0)
    res.index_map =
        snap_index_to_edges(res.index_map, stack, snap, std::max(1, (snap - 1) / 2), 3.0f);
  const int erosion = options.edge_erosion_px >= 0 ? options.edge_erosion_px
                      : snap > 0                   ? 0
                      : options.guided_aggregation ? (aggregate > 1 ? options.guide_window / 2 : 0)
                                                   : aggregate / 5;
  if (erosion > 0) {
    // Shrink the nearer object (shorter WD): with the WD falling along the stack its index is
    // the larger one, so a grey erosion; with the WD rising, a dilation.
    const cv::Mat disk =
        cv::getStructuringElement(cv::MORPH_ELLIPSE, {2 * erosion + 1, 2 * erosion + 1});
    if (wd_um.back() < wd_um.front())
      cv::erode(res.index_map, res.index_map, disk);
    else
      cv::dilate(res.index_map, res.index_map, disk);
  }
}

/// Marks invalid the pixels whose index strays from its median neighbourhood or from the mode
/// of its labelled region.
void reject_outliers(const ShapeFromFocusOptions& options, int depth, ShapeFromFocusResult& res) {
  const int rows = res.index_map.rows, cols = res.index_map.cols;
  if (options.median_kernel > 0) {
    cv::Mat med;
    cv::medianBlur(res.index_map, med, options.median_kernel);
    for (int r = 0; r < rows; ++r) {
      const float* m = med.ptr<float>(r);
      const float* i = res.index_map.ptr<float>(r);
      std::uint8_t* ok = res.valid.ptr<std::uint8_t>(r);
      for (int c = 0; c < cols; ++c)
        if (std::abs(i[c] - m[c]) > options.max_median_deviation) ok[c] = 0;
    }
  }

  if (options.mode_tolerance_steps >= 0) {
    const cv::Mat labels = options.region_labels.empty()
                               ? region_labels_from_threshold(res.all_in_focus, rows * cols / 100)
                               : options.region_labels;
    if (labels.type() != CV_32SC1 || labels.size() != res.index_map.size())
      throw std::invalid_argument(
          "shape_from_focus: region labels must be CV_32SC1 of the image size");
    std::map<int, std::vector<int>> hist;  // label -> count per integer index
    for (int r = 0; r < rows; ++r)
      for (int c = 0; c < cols; ++c) {
        const int label = labels.at<int>(r, c);
        if (label <= 0 || !res.valid.at<std::uint8_t>(r, c)) continue;
        auto& h = hist[label];
        if (h.empty()) h.assign(depth, 0);
        ++h[std::clamp(static_cast<int>(std::lround(res.index_map.at<float>(r, c))), 0, depth - 1)];
      }
    std::map<int, int> mode;  // regions whose mode (+-1 index) holds enough of their pixels
    for (const auto& [label, h] : hist) {
      const int m = static_cast<int>(std::max_element(h.begin(), h.end()) - h.begin());
      int near = 0, all = 0;
      for (int k = 0; k < depth; ++k) {
        all += h[k];
        if (std::abs(k - m) <= 1) near += h[k];
      }
      if (near >= options.mode_min_share * all) mode[label] = m;
    }
    for (int r = 0; r < rows; ++r)
      for (int c = 0; c < cols; ++c) {
        const int label = labels.at<int>(r, c);
        auto it = mode.find(label);
        if (it == mode.end()) continue;
        if (std::abs(res.index_map.at<float>(r, c) - it->second) > options.mode_tolerance_steps)
          res.valid.at<std::uint8_t>(r, c) = 0;
      }
  }
}

/// Heights from the index map: raw where valid (NaN elsewhere), then the smooth surface fit.
void heights_from_index(const std::vector<double>& wd_um, const ShapeFromFocusOptions& options,
                        ShapeFromFocusResult& res) {
  const int rows = res.index_map.rows, cols = res.index_map.cols;
  const double wd_max = *std::max_element(wd_um.begin(), wd_um.end());
  res.raw_height_um.create(rows, cols, CV_32FC1);
  int n_valid = 0;
  for (int r = 0; r < rows; ++r) {
    const float* i = res.index_map.ptr<float>(r);
    const std::uint8_t* ok = res.valid.ptr<std::uint8_t>(r);
    float* h = res.raw_height_um.ptr<float>(r);
    for (int c = 0; c < cols; ++c) {
      if (ok[c]) {
        h[c] = static_cast<float>(wd_max - at_fractional_index(wd_um, i[c]));
        ++n_valid;
      } else {
        h[c] = std::numeric_limits<float>::quiet_NaN();
      }
    }
  }
  res.valid_fraction = static_cast<double>(n_valid) / (static_cast<double>(rows) * cols);
  if (options.fit_surface && n_valid > 0) {
    cv::Mat filled = res.raw_height_um.clone();
    filled.setTo(0, res.valid == 0);
    // The edge scale in height units: the median WD step of the stack.
    std::vector<double> steps;
    for (std::size_t k = 1; k < wd_um.size(); ++k)
      steps.push_back(std::abs(wd_um[k] - wd_um[k - 1]));
    std::nth_element(steps.begin(), steps.begin() + static_cast<std::ptrdiff_t>(steps.size() / 2),
                     steps.end());
    const double edge_scale =
        options.edge_scale_steps > 0
            ? options.edge_scale_steps * std::max(steps[steps.size() / 2], 1e-6)
            : 0.0;
    res.height_um = fit_smooth_surface(filled, res.valid, options.smoothness,
                                       options.node_spacing_px, edge_scale);
  } else {
    res.height_um = res.raw_height_um.clone();
  }
}

}  // namespace

cv::Mat region_labels_from_threshold(const cv::Mat& image, int min_area_px) {
  cv::Mat labels = cv::Mat::zeros(image.size(), CV_32SC1);
  // Eroded: a brightness outline is a pixel or two off a height step, and the pixels there
  // are the ones the height-step refinement placed; the threshold only judges the interiors.
  const cv::Mat disk = cv::getStructuringElement(cv::MORPH_ELLIPSE, {7, 7});
  int label = 1;
  for (bool dark : {false, true})
    for (const auto& r : rois_from_threshold(image, -1, dark, min_area_px)) {
      cv::Mat inside;
      cv::erode(r.mask, inside, disk);
      labels.setTo(label++, inside);
    }
  return labels;
}

ShapeFromFocusResult shape_from_focus(const std::vector<cv::Mat>& stack,
                                      const std::vector<double>& wd_um,
                                      const ShapeFromFocusOptions& options) {
  check_shape_from_focus_inputs(stack, wd_um, options);
  const int rows = stack.front().rows, cols = stack.front().cols;
  int aggregate = 1;
  const std::vector<cv::Mat> lnv = focus_measure(stack, options, aggregate);

  ShapeFromFocusResult res;
  res.index_map.create(rows, cols, CV_32FC1);
  res.aggregate_window = aggregate;
  res.valid.create(rows, cols, CV_8UC1);
  res.all_in_focus.create(rows, cols, CV_8UC1);
  pick_sharpest(lnv, stack, options, res);
  fix_index_at_edges(stack, wd_um, options, aggregate, res);
  reject_outliers(options, static_cast<int>(stack.size()), res);
  heights_from_index(wd_um, options, res);
  return res;
}

}  // namespace semservo::vision
