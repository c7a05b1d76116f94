#include "semservo/io/plot.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include <fmt/format.h>
#include <opencv2/imgproc.hpp>

#include "semservo/io/image_file.hpp"

namespace semservo::io {

namespace {

constexpr int kFont = cv::FONT_HERSHEY_SIMPLEX;
constexpr double kTickFont = 0.45, kLabelFont = 0.55, kTitleFont = 0.65, kLegendFont = 0.45;
const cv::Scalar kInk(40, 40, 40), kGrid(230, 230, 230), kMinorGrid(242, 242, 242),
    kWhite(255, 255, 255), kRefLine(60, 60, 200);

std::string tick_label(double v, double step) {
  if (v == 0) return "0";
  const double a = std::fabs(v);
  if (a >= 1e5 || a < 1e-3) return fmt::format("{:.2g}", v);
  const int decimals = step >= 1 ? 0 : static_cast<int>(std::ceil(-std::log10(step) - 1e-9));
  return fmt::format("{:.{}f}", v, std::min(decimals, 6));
}

struct Range {
  double lo = std::numeric_limits<double>::infinity();
  double hi = -std::numeric_limits<double>::infinity();
  void add(double v) {
    lo = std::min(lo, v);
    hi = std::max(hi, v);
  }
  bool valid() const { return lo <= hi; }
  void widen_if_flat() {
    if (hi - lo < 1e-12) lo -= 0.5, hi += 0.5;
  }
};

/// The plot area and the mapping of data to its pixels; x is in log10 units with log_x.
struct Axes {
  cv::Rect area;
  bool log_x = false;
  bool empty = false;
  Range x, y;
  std::vector<double> x_ticks, y_ticks;  ///< linear axes only (log x draws decades)

  double x_of(double data_x) const { return log_x ? std::log10(data_x) : data_x; }
  bool usable(double data_x, double data_y) const {
    return std::isfinite(data_x) && std::isfinite(data_y) && (!log_x || data_x > 0);
  }
  int px(double axis_x) const {
    return area.x + static_cast<int>(std::lround((axis_x - x.lo) / (x.hi - x.lo) * area.width));
  }
  int py(double data_y) const {
    return area.y + area.height -
           static_cast<int>(std::lround((data_y - y.lo) / (y.hi - y.lo) * area.height));
  }
};

/// Ticks for a linear axis: each end that is not fixed grows to the outer tick.
std::vector<double> linear_ticks(Range& r, bool lo_fixed, bool hi_fixed) {
  auto t = nice_ticks(r.lo, r.hi);
  const double eps = 1e-9 * (r.hi - r.lo);
  if (t.empty()) return t;
  if (!lo_fixed) r.lo = std::min(r.lo, t.front());
  if (!hi_fixed) r.hi = std::max(r.hi, t.back());
  std::erase_if(t, [&](double v) { return v < r.lo - eps || v > r.hi + eps; });
  return t;
}

Axes make_axes(const std::vector<PlotSeries>& series, const PlotOptions& o, cv::Rect area) {
  Axes a;
  a.area = area;
  a.log_x = o.log_x;
  for (const auto& s : series)
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!a.usable(s.x[i], s.y[i])) continue;
      a.x.add(a.x_of(s.x[i]));
      a.y.add(s.y[i]);
    }
  if (a.y.valid())
    for (double l : o.h_lines)
      if (std::isfinite(l)) a.y.add(l);
  a.empty = !a.x.valid();
  if (a.empty) a.x = {0, 1}, a.y = {0, 1};
  if (o.y_min) a.y.lo = *o.y_min;
  if (o.y_max) a.y.hi = *o.y_max;
  a.x.widen_if_flat();
  a.y.widen_if_flat();
  if (!a.log_x) a.x_ticks = linear_ticks(a.x, false, false);
  a.y_ticks = linear_ticks(a.y, o.y_min.has_value(), o.y_max.has_value());
  return a;
}

void put_centred(cv::Mat& img, const std::string& text, cv::Point centre_bottom, double scale) {
  const auto sz = cv::getTextSize(text, kFont, scale, 1, nullptr);
  cv::putText(img, text, {centre_bottom.x - sz.width / 2, centre_bottom.y}, kFont, scale, kInk, 1,
              cv::LINE_AA);
}

/// A vertical grid line with its tick mark under the area and, when not empty, its label.
void x_tick(cv::Mat& img, const Axes& a, int x, const cv::Scalar& grid, int mark,
            const std::string& label) {
  const int bottom = a.area.y + a.area.height;
  cv::line(img, {x, a.area.y}, {x, bottom}, grid, 1);
  cv::line(img, {x, bottom}, {x, bottom + mark}, kInk, 1);
  if (!label.empty()) put_centred(img, label, {x, bottom + 22}, kTickFont);
}

void draw_x_axis(cv::Mat& img, const Axes& a) {
  if (!a.log_x) {
    const double step = a.x_ticks.size() > 1 ? a.x_ticks[1] - a.x_ticks[0] : 1;
    for (double v : a.x_ticks) x_tick(img, a, a.px(v), kGrid, 5, tick_label(v, step));
    return;
  }
  // Decades with minor lines at 2..9 x 10^e, labelled at 1, 2 and 5.
  for (int e = static_cast<int>(std::floor(a.x.lo)); e <= static_cast<int>(std::ceil(a.x.hi));
       ++e) {
    for (int m = 1; m < 10; ++m) {
      const double lv = e + std::log10(static_cast<double>(m));
      if (lv < a.x.lo - 1e-9 || lv > a.x.hi + 1e-9) continue;
      const bool labelled = m == 1 || m == 2 || m == 5;
      x_tick(img, a, a.px(lv), m == 1 ? kGrid : kMinorGrid, m == 1 ? 6 : 3,
             labelled ? tick_label(std::pow(10.0, lv), std::pow(10.0, std::min(0, e))) : "");
    }
  }
}

void draw_y_axis(cv::Mat& img, const Axes& a, const std::vector<double>& h_lines) {
  const double step = a.y_ticks.size() > 1 ? a.y_ticks[1] - a.y_ticks[0] : 1;
  for (double v : a.y_ticks) {
    const int y = a.py(v);
    cv::line(img, {a.area.x, y}, {a.area.x + a.area.width, y}, kGrid, 1);
    cv::line(img, {a.area.x - 5, y}, {a.area.x, y}, kInk, 1);
    const auto label = tick_label(v, step);
    const auto sz = cv::getTextSize(label, kFont, kTickFont, 1, nullptr);
    cv::putText(img, label, {a.area.x - 8 - sz.width, y + sz.height / 2}, kFont, kTickFont, kInk, 1,
                cv::LINE_AA);
  }
  cv::rectangle(img, a.area, kInk, 1);
  for (double l : h_lines) {  // dashed
    if (!std::isfinite(l)) continue;
    const int y = a.py(l), right = a.area.x + a.area.width;
    for (int x = a.area.x; x < right; x += 10)
      cv::line(img, {x, y}, {std::min(x + 5, right), y}, kRefLine, 1);
  }
}

cv::Scalar colour_of(const std::vector<PlotSeries>& series, std::size_t i) {
  const auto& p = plot_palette();
  return series[i].colour.value_or(p[i % p.size()]);
}

/// Draws into the plot area only, so a fixed y range clips what lies outside it.
void draw_series(cv::Mat& img, const Axes& a, const std::vector<PlotSeries>& series) {
  cv::Mat inside = img(a.area);
  const cv::Point origin = a.area.tl();
  for (std::size_t si = 0; si < series.size(); ++si) {
    const auto& s = series[si];
    const cv::Scalar c = colour_of(series, si);
    std::vector<cv::Point> run;
    auto flush = [&] {
      if (s.line && run.size() > 1) cv::polylines(inside, run, false, c, 2, cv::LINE_AA);
      run.clear();
    };
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!a.usable(s.x[i], s.y[i])) {
        flush();
        continue;
      }
      const cv::Point p = cv::Point(a.px(a.x_of(s.x[i])), a.py(s.y[i])) - origin;
      run.push_back(p);
      if (s.markers) cv::circle(inside, p, 3, c, cv::FILLED, cv::LINE_AA);
    }
    flush();
  }
}

void draw_labels(cv::Mat& img, const PlotOptions& o, const cv::Rect& area) {
  if (!o.title.empty()) put_centred(img, o.title, {img.cols / 2, 30}, kTitleFont);
  if (!o.x_label.empty())
    put_centred(img, o.x_label, {area.x + area.width / 2, img.rows - 18}, kLabelFont);
  if (o.y_label.empty()) return;
  int base = 0;
  const auto sz = cv::getTextSize(o.y_label, kFont, kLabelFont, 1, &base);
  cv::Mat label(sz.height + base + 6, sz.width + 4, CV_8UC3, kWhite);
  cv::putText(label, o.y_label, {2, sz.height + 2}, kFont, kLabelFont, kInk, 1, cv::LINE_AA);
  cv::Mat rotated;
  cv::rotate(label, rotated, cv::ROTATE_90_COUNTERCLOCKWISE);
  const int y0 = std::max(0, area.y + (area.height - rotated.rows) / 2);
  if (y0 + rotated.rows <= img.rows && rotated.cols + 8 <= area.x)
    rotated.copyTo(img(cv::Rect(8, y0, rotated.cols, rotated.rows)));
}

/// The legend's box in a corner of the area.
cv::Rect legend_box(const std::vector<PlotSeries>& series, LegendCorner corner,
                    const cv::Rect& area) {
  int text_w = 0;
  for (const auto& s : series)
    text_w = std::max(text_w, cv::getTextSize(s.label, kFont, kLegendFont, 1, nullptr).width);
  const int rows = static_cast<int>(series.size());
  const bool lower = corner == LegendCorner::lower_right || corner == LegendCorner::lower_left;
  const bool left = corner == LegendCorner::lower_left || corner == LegendCorner::upper_left;
  const int lx = left ? area.x + 16 : area.x + area.width - text_w - 50;
  const int ly = lower ? area.y + area.height - rows * 20 - 10 : area.y + 10;
  return {lx - 6, ly - 4, text_w + 50, rows * 20 + 6};
}

/// How much of the curves a box would hide: samples along every drawn segment inside it.
int hidden_by(const Axes& a, const std::vector<PlotSeries>& series, const cv::Rect& box) {
  int n = 0;
  for (const auto& s : series) {
    bool joined = false;  // the previous point was drawn: the segment to it counts
    cv::Point2d prev;
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!a.usable(s.x[i], s.y[i])) {
        joined = false;
        continue;
      }
      const cv::Point2d p(a.px(a.x_of(s.x[i])), a.py(s.y[i]));
      for (int k = 0; k <= 16; ++k) {
        const cv::Point2d q = joined && s.line ? prev + (p - prev) * (k / 16.0) : p;
        n += box.contains(cv::Point(static_cast<int>(q.x), static_cast<int>(q.y))) ? 1 : 0;
      }
      prev = p;
      joined = true;
    }
  }
  return n;
}

void draw_legend(cv::Mat& img, const Axes& a, const std::vector<PlotSeries>& series,
                 std::optional<LegendCorner> corner) {
  if (series.empty() || (series.size() == 1 && series[0].label.empty())) return;
  if (!corner) {  // the corner that hides the least of the curves
    int best = std::numeric_limits<int>::max();
    for (auto c : {LegendCorner::upper_right, LegendCorner::lower_right, LegendCorner::upper_left,
                   LegendCorner::lower_left}) {
      const int hidden = hidden_by(a, series, legend_box(series, c, a.area));
      if (hidden < best) best = hidden, corner = c;
    }
  }
  const cv::Rect box = legend_box(series, *corner, a.area);
  cv::rectangle(img, box, kWhite, cv::FILLED);
  cv::rectangle(img, box, kGrid, 1);
  const int lx = box.x + 6;
  int ly = box.y + 4;
  for (std::size_t si = 0; si < series.size(); ++si) {
    const auto& s = series[si];
    const cv::Scalar c = colour_of(series, si);
    if (s.line) cv::line(img, {lx, ly + 8}, {lx + 28, ly + 8}, c, 2, cv::LINE_AA);
    if (s.markers) cv::circle(img, {lx + 14, ly + 8}, 3, c, cv::FILLED, cv::LINE_AA);
    cv::putText(img, s.label, {lx + 36, ly + 13}, kFont, kLegendFont, kInk, 1, cv::LINE_AA);
    ly += 20;
  }
}

}  // namespace

const std::vector<cv::Scalar>& plot_palette() {
  static const std::vector<cv::Scalar> p = {{180, 119, 31},  {14, 127, 255},  {44, 160, 44},
                                            {40, 39, 214},   {189, 103, 148}, {75, 86, 140},
                                            {194, 119, 227}, {127, 127, 127}};
  return p;
}

std::vector<double> nice_ticks(double lo, double hi, int target) {
  if (!std::isfinite(lo) || !std::isfinite(hi)) return {};
  if (hi < lo) std::swap(lo, hi);
  if (hi - lo < 1e-300) {
    lo -= 1;
    hi += 1;
  }
  double raw = (hi - lo) / std::max(1, target);
  double mag = std::pow(10.0, std::floor(std::log10(raw)));
  double norm = raw / mag;
  double step = (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * mag;
  std::vector<double> t;
  const double first = std::floor(lo / step + 1e-9), last = std::ceil(hi / step - 1e-9);
  for (double k = first; k <= last + 0.5; k += 1) {
    double v = k * step;
    t.push_back(std::fabs(v) < step * 1e-9 ? 0.0 : v);
  }
  return t;
}

cv::Mat render_plot(const std::vector<PlotSeries>& series, const PlotOptions& o) {
  const int w = std::max(o.width_px, 200), h = std::max(o.height_px, 150);
  cv::Mat img(h, w, CV_8UC3, kWhite);
  const int left = 90, right = 30, top = 50, bottom = 70;
  const Axes a = make_axes(series, o, cv::Rect(left, top, w - left - right, h - top - bottom));
  draw_x_axis(img, a);
  draw_y_axis(img, a, o.h_lines);
  draw_series(img, a, series);
  draw_labels(img, o, a.area);
  draw_legend(img, a, series, o.legend);
  if (a.empty) {
    cv::putText(img, "no data", {a.area.x + a.area.width / 2 - 30, a.area.y + a.area.height / 2},
                kFont, 0.6, cv::Scalar(120, 120, 120), 1, cv::LINE_AA);
  }
  return img;
}

core::Status write_plot_png(const std::string& path, const std::vector<PlotSeries>& series,
                            const PlotOptions& options) {
  return write_png(path, render_plot(series, options));
}

}  // namespace semservo::io
