#include "semservo/vision/part_locator.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

namespace semservo::vision {

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kDeg = kPi / 180.0;

cv::Mat to_float(const cv::Mat& image, const char* what) {
  if (image.empty()) throw std::invalid_argument(std::string(what) + ": empty image");
  if (image.channels() != 1)
    throw std::invalid_argument(std::string(what) + ": image must be single-channel");
  cv::Mat f;
  image.convertTo(f, CV_32F);
  return f;
}

cv::Mat gaussian(const cv::Mat& f, double sigma) {
  cv::Mat out;
  cv::GaussianBlur(f, out, cv::Size(), sigma, sigma, cv::BORDER_REFLECT);
  return out;
}

/// Quantile of the pixels of `f` (CV_32F) where `mask` is set (all when empty), on a sample of
/// at most about 40,000 pixels.
double quantile(const cv::Mat& f, const cv::Mat& mask, double q) {
  std::vector<float> v;
  const int step = std::max(1, static_cast<int>(std::sqrt(f.total() / 40000.0)));
  for (int r = 0; r < f.rows; r += step) {
    const float* p = f.ptr<float>(r);
    const uchar* m = mask.empty() ? nullptr : mask.ptr<uchar>(r);
    for (int c = 0; c < f.cols; c += step)
      if (!m || m[c]) v.push_back(p[c]);
  }
  if (v.empty()) return 0;
  const auto k = static_cast<std::size_t>(std::clamp(q, 0.0, 1.0) * (v.size() - 1));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(k), v.end());
  return v[k];
}

/// Robust standard deviation (1.4826 x median absolute deviation).
double robust_sigma(const cv::Mat& f, const cv::Mat& mask) {
  const double med = quantile(f, mask, 0.5);
  cv::Mat dev = cv::abs(f - med);
  return 1.4826 * quantile(dev, mask, 0.5);
}

/// Median over a square window of about `window_px` side, computed on a reduced copy (the
/// background varies slowly) and brought back to full size.
cv::Mat median_background(const cv::Mat& f, double window_px) {
  const double lo = quantile(f, {}, 0.001), hi = quantile(f, {}, 0.999);
  const double scale = hi > lo ? 255.0 / (hi - lo) : 1.0;
  cv::Mat f8;
  f.convertTo(f8, CV_8U, scale, -lo * scale);
  const int d = std::max(1, static_cast<int>(window_px / 24));
  cv::Mat small = f8;
  if (d > 1) cv::resize(f8, small, cv::Size(), 1.0 / d, 1.0 / d, cv::INTER_AREA);
  int k = static_cast<int>(std::lround(window_px / d)) | 1;
  k = std::clamp(k, 3, 2 * (std::min(small.rows, small.cols) / 2) - 1);
  cv::Mat med;
  cv::medianBlur(small, med, std::max(k, 3));
  cv::Mat med_f, up;
  med.convertTo(med_f, CV_32F, 1.0 / scale, lo);
  if (d > 1)
    cv::resize(med_f, up, f.size(), 0, 0, cv::INTER_LINEAR);
  else
    up = med_f;
  return up;
}

/// Dominant edge orientation of a square's outline, in (-45, 45] deg: the gradient directions
/// phi of its four sides agree modulo 90 deg, so the |grad|^2-weighted mean of 4 phi gives it
/// (noise and rounded corners spread over all of 4 phi and average out).
double square_angle_deg(const cv::Mat& smooth, const cv::Mat& weight_mask, cv::Rect win) {
  cv::Mat gx, gy;
  cv::Sobel(smooth(win), gx, CV_32F, 1, 0, 3);
  cv::Sobel(smooth(win), gy, CV_32F, 0, 1, 3);
  double sc = 0, ss = 0;
  for (int r = 0; r < win.height; ++r) {
    const float* px = gx.ptr<float>(r);
    const float* py = gy.ptr<float>(r);
    const uchar* m = weight_mask.ptr<uchar>(r + win.y) + win.x;
    for (int c = 0; c < win.width; ++c) {
      if (!m[c]) continue;
      const double w = px[c] * px[c] + py[c] * py[c];
      const double phi = std::atan2(py[c], px[c]);
      sc += w * std::cos(4 * phi);
      ss += w * std::sin(4 * phi);
    }
  }
  return 0.25 * std::atan2(ss, sc) / kDeg;
}

double wrap_square_deg(double a) {
  while (a > 45) a -= 90;
  while (a <= -45) a += 90;
  return a;
}

cv::Rect box_of(cv::Point2d c, cv::Size2d s, double angle_deg, cv::Size image) {
  const cv::RotatedRect rr(cv::Point2f(static_cast<float>(c.x), static_cast<float>(c.y)),
                           cv::Size2f(static_cast<float>(s.width), static_cast<float>(s.height)),
                           static_cast<float>(angle_deg));
  return rr.boundingRect() & cv::Rect(0, 0, image.width, image.height);
}

// ------------------------------------------------------------------------------------------
// Template fits (match_part, and find_parts' sub-pixel step)

struct Peak {
  double score = -2;
  cv::Point loc;
  cv::Point2d sub;  ///< sub-pixel offset of the peak from loc
};

Peak best_match(const cv::Mat& search, const cv::Mat& templ) {
  cv::Mat res;
  cv::matchTemplate(search, templ, res, cv::TM_CCOEFF_NORMED);
  Peak p;
  cv::minMaxLoc(res, nullptr, &p.score, nullptr, &p.loc);
  // Quadratic through the 3 x 3 neighbourhood, separably: the normalised correlation is smooth
  // near its peak once image and template are low-passed.
  auto vertex = [](double a, double b, double c) {
    const double d = a - 2 * b + c;
    return d < 0 ? std::clamp(0.5 * (a - c) / d, -0.5, 0.5) : 0.0;
  };
  const int x = p.loc.x, y = p.loc.y;
  if (x > 0 && x < res.cols - 1)
    p.sub.x = vertex(res.at<float>(y, x - 1), res.at<float>(y, x), res.at<float>(y, x + 1));
  if (y > 0 && y < res.rows - 1)
    p.sub.y = vertex(res.at<float>(y - 1, x), res.at<float>(y, x), res.at<float>(y + 1, x));
  return p;
}

struct Fit {
  double score = -2;
  cv::Point2d centre;  ///< of the template, in the search image's pixels
  double angle_deg = 0;
};

/// The template (made by `at(angle)`, `crop` x `crop`, its centre at (crop - 1) / 2) matched in
/// `s`(region) at turns lo..hi every `step` deg; then, around the best, turns a quarter step
/// apart in a window of +-3 px, a parabola through the best of those and its neighbours for the
/// sub-step turn, and a sub-pixel peak at that turn.
template <class At>
Fit fit_turns(const cv::Mat& s, cv::Rect region, const At& at, int crop, double lo, double hi,
              double step) {
  const int n = std::max(0, static_cast<int>(std::ceil((hi - lo) / step - 1e-9)));
  const cv::Mat area = s(region);
  double best_a = lo;
  Peak best;
  for (int k = 0; k <= n; ++k) {
    const double a = n ? lo + k * (hi - lo) / n : 0.5 * (lo + hi);
    const Peak p = best_match(area, at(a));
    if (p.score > best.score) best = p, best_a = a;
  }
  const int reach = 3;
  const cv::Rect fine =
      cv::Rect(best.loc.x - reach, best.loc.y - reach, crop + 2 * reach, crop + 2 * reach) &
      cv::Rect(0, 0, area.cols, area.rows);
  const cv::Mat sf = area(fine);
  const double fstep = (n ? (hi - lo) / n : step) / 4;
  std::vector<double> angles, scores;
  for (int k = -4; k <= 4; ++k) {
    const double a = std::clamp(best_a + k * fstep, lo, hi);
    if (!angles.empty() && a <= angles.back()) continue;
    angles.push_back(a);
    scores.push_back(best_match(sf, at(a)).score);
  }
  const auto i =
      static_cast<std::size_t>(std::max_element(scores.begin(), scores.end()) - scores.begin());
  double a_star = angles[i];
  if (i > 0 && i + 1 < scores.size()) {
    const double d = scores[i - 1] - 2 * scores[i] + scores[i + 1];
    if (d < 0) a_star += std::clamp(0.5 * (scores[i - 1] - scores[i + 1]) / d, -0.5, 0.5) * fstep;
  }
  const Peak p = best_match(sf, at(a_star));
  Fit f;
  f.score = p.score;
  f.angle_deg = a_star;
  const double half = 0.5 * (crop - 1);
  f.centre = {region.x + fine.x + p.loc.x + p.sub.x + half,
              region.y + fine.y + p.loc.y + p.sub.y + half};
  return f;
}

/// A bright square of side `side` turned by `angle_deg` in a `crop` x `crop` template (centre at
/// (crop - 1) / 2, 4 x 4 samples a pixel) low-passed by `sigma`: the model of a part.
cv::Mat square_model(double side, double angle_deg, int crop, double sigma) {
  cv::Mat m(crop, crop, CV_32F);
  const double ca = std::cos(angle_deg * kDeg), sa = std::sin(angle_deg * kDeg), h = 0.5 * side;
  const double c0 = 0.5 * (crop - 1);
  for (int r = 0; r < crop; ++r)
    for (int c = 0; c < crop; ++c) {
      int in = 0;
      for (int j = 0; j < 4; ++j)
        for (int i = 0; i < 4; ++i) {
          const double x = c - c0 - 0.375 + 0.25 * i, y = r - c0 - 0.375 + 0.25 * j;
          in += std::abs(ca * x + sa * y) <= h && std::abs(-sa * x + ca * y) <= h;
        }
      m.at<float>(r, c) = static_cast<float>(in) / 16.0f;
    }
  return sigma > 0 ? gaussian(m, sigma) : m;
}

// ------------------------------------------------------------------------------------------
// find_parts

struct PartScene {
  cv::Mat residual;  ///< smoothed image minus the median background, times the polarity
  cv::Mat smooth;    ///< smoothed image (angle)
  cv::Mat light;     ///< lightly smoothed image (the symmetry step keeps the rims' detail)
  cv::Mat allowed;   ///< CV_8U: not excluded
  double sigma_n = 0;
  double side = 0;
};

/// Soft membership of a half-maximum contour: 0 under a quarter of the plateau, 1 over three
/// quarters, so that noise in the background does not pull the centroid.
inline double soft_weight(double r, double plateau) {
  return std::clamp((r / plateau - 0.25) * 2.0, 0.0, 1.0);
}

/// Sub-pixel pose of the candidate around `seed`: a soft-thresholded centroid and second
/// moments (side = sqrt(12 var) for a uniform square), iterated on a window that follows it,
/// restricted to `region` (the candidate's dilated component) so that neighbours stay out.
std::optional<PartPose> refine_part(const PartScene& s, const cv::Mat& region, cv::Point2d seed,
                                    double plateau, double& soft_area) {
  const cv::Rect img(0, 0, s.residual.cols, s.residual.rows);
  const int half = static_cast<int>(std::ceil(s.side * 1.1 + 3));
  cv::Point2d c = seed;
  double m0 = 0, sxx = 0, syy = 0, sxy = 0;
  cv::Rect win;
  for (int it = 0; it < 3; ++it) {
    win = cv::Rect(static_cast<int>(std::lround(c.x)) - half,
                   static_cast<int>(std::lround(c.y)) - half, 2 * half + 1, 2 * half + 1) &
          img;
    double sx = 0, sy = 0;
    m0 = sxx = syy = sxy = 0;
    for (int r = win.y; r < win.y + win.height; ++r) {
      const float* p = s.residual.ptr<float>(r);
      const uchar* m = region.ptr<uchar>(r);
      for (int col = win.x; col < win.x + win.width; ++col) {
        if (!m[col]) continue;
        const double w = soft_weight(p[col], plateau);
        m0 += w, sx += w * col, sy += w * r;
        sxx += w * col * col, syy += w * r * r, sxy += w * col * r;
      }
    }
    if (m0 <= 0) return std::nullopt;
    c = {sx / m0, sy / m0};
  }
  const double vxx = sxx / m0 - c.x * c.x, vyy = syy / m0 - c.y * c.y, vxy = sxy / m0 - c.x * c.y;
  PartPose p;
  p.centre_px = c;
  p.angle_deg = square_angle_deg(s.smooth, region, win);
  const double ca = std::cos(p.angle_deg * kDeg), sa = std::sin(p.angle_deg * kDeg);
  const double vu = ca * ca * vxx + 2 * ca * sa * vxy + sa * sa * vyy;
  const double vv = sa * sa * vxx - 2 * ca * sa * vxy + ca * ca * vyy;
  p.size_px = cv::Size2d(std::sqrt(std::max(12 * vu, 0.0)), std::sqrt(std::max(12 * vv, 0.0)));
  p.box = box_of(c, p.size_px, p.angle_deg, img.size());
  // Solidity: soft area over the area of the fitted square, folded to [0, 1].
  const double fill = m0 / std::max(p.size_px.area(), 1e-9);
  const double agree = std::min(p.size_px.width, p.size_px.height) /
                       std::max({p.size_px.width, p.size_px.height, 1e-9});
  const double size_ratio = std::sqrt(p.size_px.area()) / s.side;
  const double size_ok = std::min(size_ratio, 1 / std::max(size_ratio, 1e-9));
  p.score = std::clamp(std::min(fill, 1 / std::max(fill, 1e-9)) * agree * size_ok, 0.0, 1.0);
  soft_area = m0;
  return p;
}

/// The model square of side `side` fitted to the residual around `c` (normalised correlation
/// over positions within 4 px and turns within 45 deg of `angle0`): every pixel of the part
/// and its surround weighs in, where the outline's gradients alone are at the mercy of the
/// noise. nullopt when the window leaves the frame.
std::optional<Fit> fit_square(const PartScene& s, cv::Point2d c, double side, double angle0) {
  const double sigma = std::clamp(s.side / 6.0, 0.8, 6.0);
  const int crop = 2 * static_cast<int>(std::ceil(0.71 * side + 2 * sigma + 2)) + 1;
  const int reach = 4;
  const cv::Rect region(static_cast<int>(std::lround(c.x)) - crop / 2 - reach,
                        static_cast<int>(std::lround(c.y)) - crop / 2 - reach, crop + 2 * reach,
                        crop + 2 * reach);
  if ((region & cv::Rect(0, 0, s.residual.cols, s.residual.rows)) != region) return std::nullopt;
  const auto at = [&](double a) { return square_model(side, a, crop, sigma); };
  Fit f = fit_turns(s.residual, region, at, crop, angle0 - 45, angle0 + 45, 6.0);
  f.angle_deg = wrap_square_deg(f.angle_deg);
  return f;
}

/// Pearson correlation of two equally long samples.
double correlation(const std::vector<double>& a, const std::vector<double>& b) {
  const double n = static_cast<double>(a.size());
  double sa = 0, sb = 0, saa = 0, sbb = 0, sab = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    sa += a[i], sb += b[i], saa += a[i] * a[i], sbb += b[i] * b[i], sab += a[i] * b[i];
  }
  const double va = saa - sa * sa / n, vb = sbb - sb * sb / n;
  return va > 0 && vb > 0 ? (sab - sa * sb / n) / std::sqrt(va * vb) : 0.0;
}

double bilinear(const cv::Mat& f, double x, double y) {
  x = std::clamp(x, 0.0, f.cols - 1.001), y = std::clamp(y, 0.0, f.rows - 1.001);
  const int xi = static_cast<int>(x), yi = static_cast<int>(y);
  const double fx = x - xi, fy = y - yi;
  const float* r0 = f.ptr<float>(yi);
  const float* r1 = f.ptr<float>(yi + 1);
  return (1 - fy) * ((1 - fx) * r0[xi] + fx * r0[xi + 1]) +
         fy * ((1 - fx) * r1[xi] + fx * r1[xi + 1]);
}

/// The square's symmetries measured on the image: a square is unchanged by turns of 90 and
/// 180 deg about its centre (whatever its rims, texture-free blur or contrast), and by
/// reflections on its axes and diagonals (at its angle + k 45 deg). Each score is the mean
/// correlation of the disc around c with its image under those operations.
struct Symmetry {
  const cv::Mat& f;
  std::vector<cv::Point2d> v;  ///< offsets over the disc
  std::vector<double> a, b;
  Symmetry(const cv::Mat& image, double radius) : f(image) {
    const int r = static_cast<int>(std::ceil(radius));
    for (int y = -r; y <= r; ++y)
      for (int x = -r; x <= r; ++x)
        if (x * x + y * y <= radius * radius) v.emplace_back(x, y);
    a.resize(v.size()), b.resize(v.size());
  }
  template <class Map>
  double score(cv::Point2d c, const Map& map) {
    for (std::size_t i = 0; i < v.size(); ++i) {
      a[i] = bilinear(f, c.x + v[i].x, c.y + v[i].y);
      const cv::Point2d w = map(v[i]);
      b[i] = bilinear(f, c.x + w.x, c.y + w.y);
    }
    return correlation(a, b);
  }
  double turns(cv::Point2d c) {
    return score(c, [](cv::Point2d p) { return -p; }) +
           score(c, [](cv::Point2d p) { return cv::Point2d(-p.y, p.x); });
  }
  double mirrors(cv::Point2d c, double angle_deg) {
    double sum = 0;
    for (int k = 0; k < 4; ++k) {
      const double t = 2 * (angle_deg + 45.0 * k) * kDeg, c2 = std::cos(t), s2 = std::sin(t);
      sum += score(
          c, [&](cv::Point2d p) { return cv::Point2d(c2 * p.x + s2 * p.y, s2 * p.x - c2 * p.y); });
    }
    return sum;
  }
};

/// The disc the symmetries are measured on: the square's outline and rims, few of its
/// corners' surround (substrate texture there is not symmetric).
double symmetry_radius(double side) { return 0.6 * side + 1; }

/// Vertex of the parabola through (-h, a), (0, b), (h, c), within +-h.
double parabola_vertex(double a, double b, double c, double h) {
  const double d = a - 2 * b + c;
  return d < 0 ? std::clamp(0.5 * (a - c) / d, -1.0, 1.0) * h : 0.0;
}

/// Centre by the turn symmetry (a grid of 0.5 px, then of 0.125 px, then a parabola each way),
/// angle by the mirror symmetry (1 deg steps within 12 deg of angle0, then 0.125 deg, then a
/// parabola); the mirrors repeat every 45 deg, so the angle kept is the one nearest angle0.
void refine_by_symmetry(const cv::Mat& f, double side, cv::Point2d& c, double& angle_deg) {
  Symmetry sym(f, symmetry_radius(side));
  auto grid = [&](double step, int n) {
    double best = -1e9;
    cv::Point2d bc = c;
    for (int j = -n; j <= n; ++j)
      for (int i = -n; i <= n; ++i) {
        const double v = sym.turns(c + step * cv::Point2d(i, j));
        if (v > best) best = v, bc = c + step * cv::Point2d(i, j);
      }
    c = bc;
  };
  grid(0.5, 2);
  grid(0.125, 3);
  const double h = 0.125;
  const double s0 = sym.turns(c);
  c.x += parabola_vertex(sym.turns(c - cv::Point2d(h, 0)), s0, sym.turns(c + cv::Point2d(h, 0)), h);
  c.y += parabola_vertex(sym.turns(c - cv::Point2d(0, h)), s0, sym.turns(c + cv::Point2d(0, h)), h);
  auto sweep = [&](double from, double step, int n) {
    double best = -1e9, ba = from;
    for (int k = -n; k <= n; ++k) {
      const double v = sym.mirrors(c, from + k * step);
      if (v > best) best = v, ba = from + k * step;
    }
    return ba;
  };
  double a = sweep(angle_deg, 1.0, 8);
  a = sweep(a, 0.25, 4);
  a += parabola_vertex(sym.mirrors(c, a - 0.125), sym.mirrors(c, a), sym.mirrors(c, a + 0.125),
                       0.125);
  // The mirrors of a square repeat every 45 deg: keep the turn nearest the model fit's.
  a += 45.0 * std::round((angle_deg - a) / 45.0);
  angle_deg = wrap_square_deg(a);
}

/// Candidates of one polarity: components over a noise threshold whose area fits the
/// expected size, each refined to a sub-pixel pose.
void candidates(const PartScene& s, std::vector<PartPose>& out) {
  const double t = 4.0 * s.sigma_n;
  cv::Mat bin = (s.residual > t) & s.allowed;
  cv::Mat labels, stats, cents;
  const int n = cv::connectedComponentsWithStats(bin, labels, stats, cents, 8, CV_32S);
  const double a_exp = s.side * s.side;
  const int grow = static_cast<int>(std::ceil(s.side / 6.0)) + 2;
  const cv::Mat kernel = cv::getStructuringElement(cv::MORPH_ELLIPSE, {2 * grow + 1, 2 * grow + 1});
  const cv::Rect img(0, 0, bin.cols, bin.rows);
  cv::Mat region(bin.size(), CV_8U, cv::Scalar(0));  // one candidate's pixels at a time
  for (int l = 1; l < n; ++l) {
    const int area = stats.at<int>(l, cv::CC_STAT_AREA);
    if (area < 0.25 * a_exp || area > 3.0 * a_exp) continue;
    const cv::Rect bb(stats.at<int>(l, cv::CC_STAT_LEFT), stats.at<int>(l, cv::CC_STAT_TOP),
                      stats.at<int>(l, cv::CC_STAT_WIDTH), stats.at<int>(l, cv::CC_STAT_HEIGHT));
    if (bb.x == 0 || bb.y == 0 || bb.br().x >= img.width || bb.br().y >= img.height) continue;
    // Work on the component's neighbourhood only (the refinement's window stays inside it).
    const int m = grow + static_cast<int>(std::ceil(1.2 * s.side)) + 6;
    const cv::Rect roi = cv::Rect(bb.x - m, bb.y - m, bb.width + 2 * m, bb.height + 2 * m) & img;
    const cv::Mat comp = labels(roi) == l;
    const double plateau = quantile(s.residual(roi), comp, 0.75);
    cv::dilate(comp, region(roi), kernel);
    region(roi) &= s.allowed(roi);
    double soft_area = 0;
    auto p = refine_part(s, region, {cents.at<double>(l, 0), cents.at<double>(l, 1)}, plateau,
                         soft_area);
    region(roi).setTo(0);
    if (!p) continue;
    const double ratio = std::sqrt(p->size_px.area()) / s.side;
    const double aspect = std::min(p->size_px.width, p->size_px.height) /
                          std::max(p->size_px.width, p->size_px.height);
    // A part's outline is square: a longer one is a fragment (a part half under a finger).
    if (ratio < 0.6 || ratio > 1.6 || aspect < 0.8 || p->score < 0.5) continue;
    const double side = std::sqrt(soft_area), margin = symmetry_radius(side) + 3;
    if (p->centre_px.x < margin || p->centre_px.y < margin || p->centre_px.x > img.width - margin ||
        p->centre_px.y > img.height - margin)
      continue;  // against the frame's edge: its outline is not all in view
    // The model fit gives the turn within 45 deg (a square against a diamond) and a score; the
    // symmetries the sub-pixel centre and the angle.
    if (const auto fit = fit_square(s, p->centre_px, side, p->angle_deg)) {
      p->centre_px = fit->centre;
      p->angle_deg = fit->angle_deg;
      p->score = std::clamp(fit->score, 0.0, 1.0);
    }
    refine_by_symmetry(s.light, side, p->centre_px, p->angle_deg);
    p->box = box_of(p->centre_px, p->size_px, p->angle_deg, img.size());
    out.push_back(*p);
  }
}

// ------------------------------------------------------------------------------------------
// match_part

double template_sigma(double side_px) { return std::clamp(side_px / 14.0, 0.7, 2.0); }

double side_of(const PartTemplate& t) {
  if (t.size_px.width > 0 && t.size_px.height > 0)
    return std::sqrt(t.size_px.width * t.size_px.height);
  return 0.5 * std::min(t.image.cols, t.image.rows);
}

/// The template turned by `delta_deg` (positive turns x towards y) about its centre, cropped
/// to `crop` x `crop` (the square every turn within the search range keeps covered).
cv::Mat rotated_template(const cv::Mat& t, double delta_deg, int crop) {
  const cv::Point2f c(0.5f * static_cast<float>(t.cols - 1), 0.5f * static_cast<float>(t.rows - 1));
  cv::Mat r;
  cv::warpAffine(t, r, cv::getRotationMatrix2D(c, -delta_deg, 1.0), t.size(), cv::INTER_LINEAR,
                 cv::BORDER_REFLECT);
  const int x0 = (t.cols - crop) / 2, y0 = (t.rows - crop) / 2;
  return r(cv::Rect(x0, y0, crop, crop)).clone();
}

// ------------------------------------------------------------------------------------------
// find_finger_tips

/// A finger candidate on the working (reduced) image.
struct Finger {
  cv::Mat mask;  ///< CV_8U, working image size
  cv::Point2d centroid;
  int side = -1;  ///< border it enters from: 0 top, 1 right, 2 bottom, 3 left
  double area = 0;
};

/// Border pixel counts of a mask: top, right, bottom, left.
std::array<int, 4> border_touch(const cv::Mat& m) {
  return {cv::countNonZero(m.row(0)), cv::countNonZero(m.col(m.cols - 1)),
          cv::countNonZero(m.row(m.rows - 1)), cv::countNonZero(m.col(0))};
}

cv::Point2d inward(int side) {
  static const cv::Point2d kInward[4] = {{0, 1}, {-1, 0}, {0, -1}, {1, 0}};
  return kInward[side];
}

/// Components of `bin` that could be a finger: large, solid, entering from one border only
/// (its tip in view: not touching the opposite border).
std::vector<Finger> finger_candidates(const cv::Mat& bin) {
  cv::Mat labels, stats, cents;
  const int n = cv::connectedComponentsWithStats(bin, labels, stats, cents, 8, CV_32S);
  std::vector<Finger> out;
  const double min_area = 0.01 * static_cast<double>(bin.total());
  for (int l = 1; l < n; ++l) {
    const int area = stats.at<int>(l, cv::CC_STAT_AREA);
    if (area < min_area) continue;
    Finger f;
    f.mask = labels == l;
    const auto touch = border_touch(f.mask);
    const int total = touch[0] + touch[1] + touch[2] + touch[3];
    if (total == 0) continue;
    f.side = static_cast<int>(std::max_element(touch.begin(), touch.end()) - touch.begin());
    if (touch[static_cast<std::size_t>(f.side)] < 0.85 * total) continue;
    std::vector<cv::Point> pts, hull;
    cv::findNonZero(f.mask, pts);
    cv::convexHull(pts, hull);
    // Not solid: texture, noise (a finger with parts against its edges keeps about 0.75).
    if (area < 0.65 * cv::contourArea(hull)) continue;
    f.area = area;
    f.centroid = {cents.at<double>(l, 0), cents.at<double>(l, 1)};
    out.push_back(std::move(f));
  }
  return out;
}

/// Extent of a mask along unit u: min and max of p . u over its pixels.
std::pair<double, double> extent(const cv::Mat& mask, cv::Point2d u) {
  std::vector<cv::Point> pts;
  cv::findNonZero(mask, pts);
  double lo = 1e300, hi = -1e300;
  for (const cv::Point& p : pts) {
    const double v = p.x * u.x + p.y * u.y;
    lo = std::min(lo, v), hi = std::max(hi, v);
  }
  return {lo, hi};
}

/// The two fingers: candidates entering from the same side whose tips reach about as far and
/// whose widths agree, closest to each other. Returns their indices, left first (left looking
/// along the axis on screen).
std::optional<std::pair<std::size_t, std::size_t>> finger_pair(const std::vector<Finger>& c) {
  std::optional<std::pair<std::size_t, std::size_t>> best;
  double best_gap = 1e300;
  for (std::size_t i = 0; i < c.size(); ++i)
    for (std::size_t j = i + 1; j < c.size(); ++j) {
      if (c[i].side != c[j].side) continue;
      const cv::Point2d a = inward(c[i].side), n(a.y, -a.x);
      const auto ui = extent(c[i].mask, a), uj = extent(c[j].mask, a);
      const double wi = c[i].area / std::max(ui.second - ui.first, 1.0),
                   wj = c[j].area / std::max(uj.second - uj.first, 1.0);
      if (std::max(wi, wj) > 1.8 * std::min(wi, wj)) continue;
      if (std::abs(ui.second - uj.second) > 0.5 * std::max(wi, wj)) continue;
      const bool i_left = c[i].centroid.dot(n) > c[j].centroid.dot(n);
      const std::size_t l = i_left ? i : j, r = i_left ? j : i;
      const double gap = extent(c[l].mask, n).first - extent(c[r].mask, n).second;
      if (gap < 0 || gap > 2.5 * std::max(wi, wj) || gap >= best_gap) continue;
      best_gap = gap;
      best = std::make_pair(l, r);
    }
  return best;
}

/// Bilinear sample; NaN outside the image.
double sample(const cv::Mat& f, cv::Point2d p) {
  if (p.x < 0 || p.y < 0 || p.x > f.cols - 1.001 || p.y > f.rows - 1.001) return std::nan("");
  const int x = static_cast<int>(p.x), y = static_cast<int>(p.y);
  const double fx = p.x - x, fy = p.y - y;
  const float* r0 = f.ptr<float>(y);
  const float* r1 = f.ptr<float>(y + 1);
  return (1 - fy) * ((1 - fx) * r0[x] + fx * r0[x + 1]) + fy * ((1 - fx) * r1[x] + fx * r1[x + 1]);
}

/// The fingers' geometry in the frame (u along the axis from `origin`, v across, left +).
struct FingerFrame {
  cv::Point2d origin, a, n;
  double width = 0;                ///< each finger, px
  double v_left = 0, v_right = 0;  ///< rough inner edges
  double u_tip = 0;                ///< rough tip end (the shorter finger)
  double threshold = 0, polarity = 1;
  cv::Point2d at(double u, double v) const { return origin + u * a + v * n; }
};

/// Profile from `from` along `dir` (unit) every 0.5 px for `len` px, each sample the mean of a
/// strip of +-4 px across; stops where the strip leaves the image.
std::vector<double> profile(const cv::Mat& f, cv::Point2d from, cv::Point2d dir, double len) {
  const cv::Point2d across(-dir.y, dir.x);
  std::vector<double> out;
  for (double t = 0; t <= len; t += 0.5) {
    double sum = 0;
    for (double o = -4; o <= 4; o += 1) {
      const double x = sample(f, from + t * dir + o * across);
      if (std::isnan(x)) return out;
      sum += x;
    }
    out.push_back(sum / 9);
  }
  return out;
}

/// Where a profile steps from one level to another: the split of the samples into a before
/// and an after that best explains them by two means (the most between-class variance), by
/// a parabola between samples; nullopt when the step goes the wrong way (sign: +1 falling).
std::optional<double> step_position(const std::vector<double>& p, double sign) {
  const std::size_t n = p.size(), m = 6;
  if (n < 2 * m + 3) return std::nullopt;
  std::vector<double> cum(n + 1, 0.0);
  for (std::size_t i = 0; i < n; ++i) cum[i + 1] = cum[i] + p[i];
  const double total = cum[n];
  std::vector<double> score(n, -1e300);
  std::size_t best = 0;
  for (std::size_t j = m; j + m <= n; ++j) {  // before = [0, j), after = [j, n)
    const double a = cum[j], b = total - a;
    const double na = static_cast<double>(j), nb = static_cast<double>(n - j);
    if (sign * (a / na - b / nb) <= 0) continue;
    score[j] = a * a / na + b * b / nb;
    if (best == 0 || score[j] > score[best]) best = j;
  }
  if (best == 0) return std::nullopt;
  double pos = static_cast<double>(best) - 0.5;  // between samples best - 1 and best
  if (best > m && best + m < n && score[best - 1] > -1e300 && score[best + 1] > -1e300)
    pos += parabola_vertex(score[best - 1], score[best], score[best + 1], 1.0);
  return pos;
}

/// The line v = v0 + slope u most stations agree with (see tol; lines through pairs of
/// stations a third of the edge apart or more), refitted on those: parts lying against the
/// edge (a third of it, in places) are outvoted rather than averaged in.
std::optional<std::pair<double, double>> consensus_line(const std::vector<cv::Point2f>& pts) {
  const std::size_t n = pts.size();
  if (n < 6) return std::nullopt;
  // Agreement within 3 robust sigmas of the stations about a first robust line, 1.5 to 3 px (a
  // blurred edge over texture scatters more than a sharp one).
  cv::Vec4f first;
  cv::fitLine(pts, first, cv::DIST_HUBER, 0, 0.01, 0.01);
  std::vector<double> res;
  for (const cv::Point2f& q : pts)
    res.push_back(std::abs((q.x - first[2]) * first[1] - (q.y - first[3]) * first[0]));
  std::nth_element(res.begin(), res.begin() + static_cast<std::ptrdiff_t>(n / 2), res.end());
  const double tol = std::clamp(3 * 1.4826 * res[n / 2], 1.5, 3.0);
  std::size_t best_count = 0;
  double best_v0 = 0, best_slope = 0;
  const std::size_t stride = std::max<std::size_t>(1, n / 40);
  for (std::size_t i = 0; i < n; i += stride)
    for (std::size_t j = i + n / 3; j < n; j += stride) {
      const double du = pts[j].x - pts[i].x;
      if (std::abs(du) < 1e-6) continue;
      const double slope = (pts[j].y - pts[i].y) / du, v0 = pts[i].y - slope * pts[i].x;
      std::size_t count = 0;
      for (const cv::Point2f& q : pts) count += std::abs(q.y - (v0 + slope * q.x)) <= tol;
      if (count > best_count) best_count = count, best_v0 = v0, best_slope = slope;
    }
  std::vector<cv::Point2f> in;
  for (const cv::Point2f& q : pts)
    if (std::abs(q.y - (best_v0 + best_slope * q.x)) <= tol) in.push_back(q);
  if (in.size() < std::max<std::size_t>(6, n / 3)) return std::nullopt;
  cv::Vec4f line;
  cv::fitLine(in, line, cv::DIST_HUBER, 0, 0.01, 0.01);
  if (std::abs(line[0]) < 0.5) return std::nullopt;
  const double slope = line[1] / line[0];
  return std::make_pair(line[3] - slope * line[2], slope);
}

/// Inner edge of one finger (side +1 left, -1 right) as a line v = v0 + slope u, fitted on
/// steps at stations along the finger behind the tip, each on a profile across the edge, by
/// consensus (a part half under the finger, or one in the gap against it, is outvoted).
/// nullopt with too few stations.
std::optional<std::pair<double, double>> inner_edge(const cv::Mat& f, const FingerFrame& g,
                                                    int side) {
  const double gap = g.v_left - g.v_right;
  const double v_edge = side > 0 ? g.v_left : g.v_right;
  // A window centred on the edge: a blurred step splits unbiased only there, so each station
  // re-centres it on its own estimate.
  const double half = std::min(0.25 * g.width, 0.45 * gap);
  std::vector<cv::Point2f> pts;
  for (double u = g.u_tip - 0.4 * g.width; u > g.u_tip - 2.5 * g.width; u -= 2) {
    std::optional<double> e = v_edge;
    for (int it = 0; it < 6 && e; ++it) {
      const double v0 = *e + side * half;  // inside the finger
      const auto j = step_position(profile(f, g.at(u, v0), -side * g.n, 2 * half), g.polarity);
      e = j ? std::optional<double>(v0 - side * 0.5 * *j) : std::nullopt;
      if (e && std::abs(*e - v_edge) > half) e.reset();
    }
    if (e) pts.emplace_back(static_cast<float>(u), static_cast<float>(*e));
  }
  return consensus_line(pts);
}

/// Tip end of one finger (u where it ends): the step along the axis on lines near its inner
/// edge (a tapered finger is narrowest at its tip), each a mean over a strip across, median
/// over the lines. A step fit, not a threshold walk: the finger's own texture and the noise
/// cross any threshold somewhere.
std::optional<double> tip_end(const cv::Mat& f, const FingerFrame& g, double v_edge, int side) {
  std::vector<double> ends;
  const double half = 0.4 * g.width;
  for (double k = 0.2; k <= 0.41; k += 0.05) {
    const double v = v_edge + side * k * g.width;
    std::optional<double> e = g.u_tip;
    for (int it = 0; it < 6 && e; ++it) {  // re-centred as the inner edges are
      const double u_lo = *e - half;
      const auto j = step_position(profile(f, g.at(u_lo, v), g.a, 2 * half), g.polarity);
      e = j ? std::optional<double>(u_lo + 0.5 * *j) : std::nullopt;
      if (e && std::abs(*e - g.u_tip) > half) e.reset();
    }
    if (e) ends.push_back(*e);
  }
  if (ends.size() < 3) return std::nullopt;
  std::nth_element(ends.begin(), ends.begin() + static_cast<std::ptrdiff_t>(ends.size() / 2),
                   ends.end());
  return ends[ends.size() / 2];
}

/// Sub-pixel tips on the full-resolution smoothed image `f`, from the rough frame `g`; the
/// axis is corrected by the inner edges' mean slope and the fit repeated once.
std::optional<FingerTips> refine_tips(const cv::Mat& f, FingerFrame g) {
  for (int it = 0; it < 3; ++it) {
    const auto l = inner_edge(f, g, 1), r = inner_edge(f, g, -1);
    if (!l || !r) return std::nullopt;
    const double v_l = l->first + l->second * g.u_tip, v_r = r->first + r->second * g.u_tip;
    const auto ul = tip_end(f, g, v_l, 1), ur = tip_end(f, g, v_r, -1);
    if (!ul || !ur) return std::nullopt;
    if (it < 2) {
      // Turn the frame onto the inner edges (parallel jaws) and measure again.
      // n is a turned by -90 deg, so the edges run along a + slope n: a turned by -atan(slope).
      const double turn = -std::atan(0.5 * (l->second + r->second));
      const cv::Point2d a(std::cos(turn) * g.a.x - std::sin(turn) * g.a.y,
                          std::sin(turn) * g.a.x + std::cos(turn) * g.a.y);
      const cv::Point2d mid = g.at(0.5 * (*ul + *ur), 0.5 * (v_l + v_r));
      g.v_left = 0.5 * (v_l - v_r), g.v_right = -g.v_left;
      g.a = a, g.n = {a.y, -a.x};
      g.origin = mid, g.u_tip = 0;
      continue;
    }
    FingerTips t;
    t.left_tip_px = g.at(*ul, l->first + l->second * *ul);
    t.right_tip_px = g.at(*ur, r->first + r->second * *ur);
    t.centre_px = 0.5 * (t.left_tip_px + t.right_tip_px);
    const double u_mid = 0.5 * (*ul + *ur);
    t.gap_px = (l->first + l->second * u_mid) - (r->first + r->second * u_mid);
    if (!(t.gap_px > 0)) return std::nullopt;
    t.axis_angle_deg = std::atan2(g.a.y, g.a.x) / kDeg;
    const cv::Rect img(0, 0, f.cols, f.rows);
    auto box = [&](double u_end, double v_edge, int side) {
      // The finger's tip portion, inset so that it holds the finger only.
      const cv::Point2d c = g.at(u_end - 0.8 * g.width, v_edge + side * 0.5 * g.width);
      const cv::RotatedRect rr(
          cv::Point2f(static_cast<float>(c.x), static_cast<float>(c.y)),
          cv::Size2f(static_cast<float>(1.2 * g.width), static_cast<float>(0.7 * g.width)),
          static_cast<float>(t.axis_angle_deg));
      return rr.boundingRect() & img;
    };
    t.left_box = box(*ul, l->first + l->second * *ul, 1);
    t.right_box = box(*ur, r->first + r->second * *ur, -1);
    return t;
  }
  return std::nullopt;
}

/// The rough frame of a finger pair found on the working image (scale `d`), in full-size px.
FingerFrame rough_frame(const Finger& left, const Finger& right, double d, const cv::Mat& f) {
  FingerFrame g;
  // The mean of the fingers' own principal axes, each turned to point inwards (the two
  // together are too wide a shape for theirs to follow the fingers).
  cv::Point2d a(0, 0);
  for (const Finger* fi : {&left, &right}) {
    const cv::Moments mi = cv::moments(fi->mask, true);
    const double th = 0.5 * std::atan2(2 * mi.mu11, mi.mu20 - mi.mu02);
    cv::Point2d ai(std::cos(th), std::sin(th));
    a += ai.dot(inward(left.side)) < 0 ? -ai : ai;
  }
  a /= cv::norm(a);
  g.a = a, g.n = {a.y, -a.x};
  cv::Mat both = left.mask | right.mask;
  const cv::Moments m = cv::moments(both, true);
  g.origin =
      d * cv::Point2d(m.m10 / m.m00, m.m01 / m.m00) + cv::Point2d(0.5 * (d - 1), 0.5 * (d - 1));
  // Extents in working px about the working centroid, then scaled.
  const cv::Point2d oc(m.m10 / m.m00, m.m01 / m.m00);
  const double oa = oc.dot(g.a), on = oc.dot(g.n);
  const auto la = extent(left.mask, g.a), ra = extent(right.mask, g.a);
  const auto ln = extent(left.mask, g.n), rn = extent(right.mask, g.n);
  g.u_tip = d * (std::min(la.second, ra.second) - oa);
  g.v_left = d * (ln.first - on), g.v_right = d * (rn.second - on);
  g.width = d * 0.5 * (ln.second - ln.first + rn.second - rn.first);
  // Levels: the fingers against the substrate, on the full-size smoothed image.
  cv::Mat fm, bg;
  cv::resize(both, fm, f.size(), 0, 0, cv::INTER_NEAREST);
  const int e = std::max(3, static_cast<int>(0.1 * g.width)) | 1;
  const cv::Mat k = cv::getStructuringElement(cv::MORPH_ELLIPSE, {e, e});
  cv::dilate(fm, bg, k);
  cv::erode(fm, fm, k);
  const double level_f = quantile(f, fm, 0.5), level_b = quantile(f, bg == 0, 0.5);
  g.threshold = 0.5 * (level_f + level_b);
  g.polarity = level_f > level_b ? 1 : -1;
  return g;
}

/// The fingers' region with thin bridges cut: a part held between closing fingers joins them
/// in the segmentation at their tips only. Eroded by 4 px (the bridge is a part's side thick
/// along the axis), each remaining component regrown by as much within the region, apart.
cv::Mat split_bridges(const cv::Mat& bin) {
  const cv::Mat k = cv::getStructuringElement(cv::MORPH_ELLIPSE, {9, 9});
  cv::Mat core, labels;
  cv::erode(bin, core, k);
  const int n = cv::connectedComponents(core, labels, 8, CV_32S);
  cv::Mat out(bin.size(), CV_8U, cv::Scalar(0)), grown;
  for (int l = 1; l < n; ++l) {
    cv::dilate(labels == l, grown, k);
    grown &= bin;
    grown.setTo(0, out);  // a pixel two components reach stays with the first: they stay apart
    cv::Mat ring;
    cv::dilate(out, ring, cv::getStructuringElement(cv::MORPH_RECT, {3, 3}));
    grown.setTo(0, ring & ~out);
    out |= grown;
  }
  return out;
}

}  // namespace

// ------------------------------------------------------------------------------------------

std::vector<PartPose> find_parts(const cv::Mat& image, double expected_side_px,
                                 const cv::Mat& exclude) {
  const cv::Mat f = to_float(image, "find_parts");
  if (!(expected_side_px > 0))
    throw std::invalid_argument("find_parts: expected side must be positive");
  if (!exclude.empty() && (exclude.size() != image.size() || exclude.type() != CV_8UC1))
    throw std::invalid_argument("find_parts: exclude must be CV_8UC1 of the image size");
  PartScene s;
  s.side = expected_side_px;
  s.smooth = gaussian(f, std::clamp(expected_side_px / 6.0, 0.8, 6.0));
  s.light = gaussian(f, 0.6);
  const cv::Mat diff = s.smooth - median_background(s.smooth, 4.0 * expected_side_px);
  s.allowed = exclude.empty() ? cv::Mat(image.size(), CV_8U, cv::Scalar(255)) : (exclude == 0);
  // A floor for a noise-free, flat frame (its MAD is 0): a hundredth of the frame's range.
  const double range = quantile(diff, s.allowed, 0.9995) - quantile(diff, s.allowed, 0.0005);
  s.sigma_n = std::max({robust_sigma(diff, s.allowed), 0.01 * range, 1e-6});
  std::vector<PartPose> out;
  for (const double polarity : {1.0, -1.0}) {
    s.residual = polarity * diff;
    std::vector<PartPose> found;
    candidates(s, found);
    for (const PartPose& p : found) {
      // A dark rim around a bright part is not a second, dark part.
      const bool overlaps = std::any_of(out.begin(), out.end(), [&](const PartPose& q) {
        return cv::norm(q.centre_px - p.centre_px) < 0.7 * expected_side_px;
      });
      if (!overlaps) out.push_back(p);
    }
  }
  std::stable_sort(out.begin(), out.end(),
                   [](const PartPose& a, const PartPose& b) { return a.score > b.score; });
  return out;
}

PartTemplate teach_part(const cv::Mat& image, const PartPose& pose, int margin_px) {
  const cv::Mat f = to_float(image, "teach_part");
  const double side = std::sqrt(std::max(pose.size_px.area(), 0.0));
  if (!(side > 0)) throw std::invalid_argument("teach_part: the pose has no size");
  if (margin_px < 0) throw std::invalid_argument("teach_part: negative margin");
  const cv::Rect img(0, 0, f.cols, f.rows);
  if (!img.contains(
          cv::Point(static_cast<int>(pose.centre_px.x), static_cast<int>(pose.centre_px.y))))
    throw std::invalid_argument("teach_part: the part's centre is outside the image");
  // Wide enough that the part stays inside at any turn of match_part's search.
  const double half_diag = 0.5 * std::hypot(pose.size_px.width, pose.size_px.height);
  const int half = static_cast<int>(std::ceil(half_diag)) + margin_px;
  const int n = 2 * half + 1;
  const double sigma = template_sigma(side);
  const int pad = static_cast<int>(std::ceil(3 * sigma)) + 1;
  cv::Mat cut;
  cv::getRectSubPix(
      f, cv::Size(n + 2 * pad, n + 2 * pad),
      cv::Point2f(static_cast<float>(pose.centre_px.x), static_cast<float>(pose.centre_px.y)), cut,
      CV_32F);
  cv::Mat t = gaussian(cut, sigma)(cv::Rect(pad, pad, n, n)).clone();
  t -= cv::mean(t)[0];
  PartTemplate out;
  out.image = t;
  out.angle_deg = pose.angle_deg;
  out.size_px = pose.size_px;
  return out;
}

std::optional<PartPose> match_part(const cv::Mat& image, const PartTemplate& templ, cv::Rect search,
                                   double max_angle_deg, double min_score) {
  const cv::Mat f = to_float(image, "match_part");
  if (templ.image.empty() || templ.image.type() != CV_32FC1)
    throw std::invalid_argument("match_part: the template must be a non-empty CV_32F image");
  if (max_angle_deg < 0) throw std::invalid_argument("match_part: negative angle range");
  const double side = side_of(templ);
  const double m = std::min(max_angle_deg, 45.0) * kDeg;
  int crop = static_cast<int>(
      std::floor(std::min(templ.image.cols, templ.image.rows) / (std::cos(m) + std::sin(m))));
  if ((crop - templ.image.cols) % 2 != 0) --crop;  // centred crop: same parity as the template
  if (crop < 5) throw std::invalid_argument("match_part: template too small");
  const cv::Rect img(0, 0, f.cols, f.rows);
  cv::Rect roi = search.area() > 0 ? search & img : img;
  if (roi.width < crop || roi.height < crop) {  // grow it around its centre to hold the template
    const cv::Point c = (roi.tl() + roi.br()) / 2;
    roi = cv::Rect(c.x - crop, c.y - crop, 2 * crop, 2 * crop) & img;
    if (roi.width < crop || roi.height < crop) return std::nullopt;
  }
  const int pad = static_cast<int>(std::ceil(3 * template_sigma(side))) + 1;
  const cv::Rect padded(roi.x - pad, roi.y - pad, roi.width + 2 * pad, roi.height + 2 * pad);
  const cv::Mat area = gaussian(f(padded & img), template_sigma(side));
  const cv::Mat s = area(roi - (padded & img).tl());
  // Coarse turns: a template corner moves by about one pixel from one to the next.
  const double step = std::clamp(1.0 / (0.5 * crop) / kDeg, 0.5, 5.0);
  const auto at = [&](double a) { return rotated_template(templ.image, a, crop); };
  const Fit fit =
      fit_turns(s, cv::Rect(0, 0, s.cols, s.rows), at, crop, -max_angle_deg, max_angle_deg, step);
  // Normalised correlation ignores contrast, and a faint blob of substrate texture can match a
  // part's shape well: the score falls with the match's contrast under half the template's
  // (gain: regression of the frame on the template), so that contrast drifts up to 2x pass.
  cv::Mat patch;
  cv::getRectSubPix(s, cv::Size(crop, crop),
                    cv::Point2f(static_cast<float>(fit.centre.x), static_cast<float>(fit.centre.y)),
                    patch, CV_32F);
  const cv::Mat t_at = at(fit.angle_deg);
  const cv::Mat t0 = t_at - cv::mean(t_at)[0];
  const double gain = (patch - cv::mean(patch)[0]).dot(t0) / std::max(t0.dot(t0), 1e-12);
  const double score = fit.score * std::clamp(gain / 0.5, 0.0, 1.0);
  if (score < min_score) return std::nullopt;
  PartPose out;
  out.centre_px = fit.centre + cv::Point2d(roi.x, roi.y);
  out.angle_deg = wrap_square_deg(templ.angle_deg + fit.angle_deg);
  // The template carries the substrate around the part where it was taught, which does not
  // move with it: the part's own symmetries give the sub-pixel centre and the angle.
  const int rpad = static_cast<int>(std::ceil(symmetry_radius(side))) + 6;
  const cv::Rect near(static_cast<int>(out.centre_px.x) - rpad,
                      static_cast<int>(out.centre_px.y) - rpad, 2 * rpad + 1, 2 * rpad + 1);
  if ((near & img) == near) {
    cv::Mat light = gaussian(f(near), 0.6);
    cv::Point2d c = out.centre_px - cv::Point2d(near.x, near.y);
    refine_by_symmetry(light, side, c, out.angle_deg);
    out.centre_px = c + cv::Point2d(near.x, near.y);
  }

  out.size_px = templ.size_px.area() > 0 ? templ.size_px : cv::Size2d(side, side);
  out.score = std::clamp(score, 0.0, 1.0);
  out.box = box_of(out.centre_px, out.size_px, out.angle_deg, f.size());
  return out;
}

std::optional<FingerTips> find_finger_tips(const cv::Mat& image) {
  const cv::Mat f = to_float(image, "find_finger_tips");
  // The fingers are tens of micrometres wide: segment them on a reduced, strongly smoothed
  // copy (noise down by the reduction and the blur), measure them on the full-size image.
  const int d = std::max(1, static_cast<int>(std::ceil(std::max(f.cols, f.rows) / 256.0)));
  cv::Mat small = f;
  if (d > 1) cv::resize(f, small, cv::Size(f.cols / d, f.rows / d), 0, 0, cv::INTER_AREA);
  small = gaussian(small, 2.0);
  const double lo = quantile(small, {}, 0.005), hi = quantile(small, {}, 0.995);
  if (!(hi > lo)) return std::nullopt;
  cv::Mat s8;
  small.convertTo(s8, CV_8U, 255.0 / (hi - lo), -lo * 255.0 / (hi - lo));
  const cv::Mat full = gaussian(f, 0.7);  // light: wider, an edge-effect rim shifts the edges
  for (const int attempt : {0, 1, 2, 3}) {
    const int type = attempt % 2 ? cv::THRESH_BINARY_INV : cv::THRESH_BINARY;
    cv::Mat bin;
    cv::threshold(s8, bin, 0, 255, type | cv::THRESH_OTSU);
    if (attempt >= 2) bin = split_bridges(bin);
    const std::vector<Finger> c = finger_candidates(bin);
    const auto pair = finger_pair(c);
    if (!pair) continue;
    const FingerFrame g = rough_frame(c[pair->first], c[pair->second], d, full);
    auto tips = refine_tips(full, g);
    if (!tips) continue;
    // The fingers' pixels, grown by the reduction's rounding and a little more: find_parts'
    // exclude. Not by the blur: a part may lie a few px from a finger, and a blurred
    // finger's skirt is a ramp, no part to find_parts; its corners are inside.
    cv::resize(c[pair->first].mask | c[pair->second].mask, tips->mask, f.size(), 0, 0,
               cv::INTER_NEAREST);
    const int grow = 2 * (d + 2) + 1;
    cv::dilate(tips->mask, tips->mask, cv::getStructuringElement(cv::MORPH_ELLIPSE, {grow, grow}));
    return tips;
  }
  return std::nullopt;
}

}  // namespace semservo::vision
