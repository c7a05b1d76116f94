#include "semservo/tasks/plot.hpp"

#include <algorithm>
#include <cmath>

#include <fmt/format.h>
#include <opencv2/imgproc.hpp>

#include "semservo/tasks/run_dir.hpp"

namespace semservo::tasks {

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

namespace {

const cv::Scalar kColours[] = {{180, 119, 31},  {14, 127, 255}, {44, 160, 44},   {40, 39, 214},
                               {189, 103, 148}, {75, 86, 140},  {194, 119, 227}, {127, 127, 127}};

std::string tick_label(double v, double step) {
  if (v == 0) return "0";
  double a = std::fabs(v);
  if (a >= 1e5 || a < 1e-3) return fmt::format("{:.2g}", v);
  int decimals = step >= 1 ? 0 : static_cast<int>(std::ceil(-std::log10(step) - 1e-9));
  return fmt::format("{:.{}f}", v, std::min(decimals, 6));
}

}  // namespace

cv::Mat render_plot(const std::vector<PlotSeries>& series, const PlotOptions& o) {
  const int w = std::max(o.width_px, 200), h = std::max(o.height_px, 150);
  cv::Mat img(h, w, CV_8UC3, cv::Scalar(255, 255, 255));
  const int font = cv::FONT_HERSHEY_SIMPLEX;
  const int left = 80, right = 20, top = 40, bottom = 60;
  const cv::Rect area(left, top, w - left - right, h - top - bottom);

  double xmin = INFINITY, xmax = -INFINITY, ymin = INFINITY, ymax = -INFINITY;
  for (const auto& s : series) {
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!std::isfinite(s.x[i]) || !std::isfinite(s.y[i])) continue;
      xmin = std::min(xmin, s.x[i]);
      xmax = std::max(xmax, s.x[i]);
      ymin = std::min(ymin, s.y[i]);
      ymax = std::max(ymax, s.y[i]);
    }
  }
  for (double l : o.h_lines) {
    if (std::isfinite(l) && std::isfinite(ymin)) {
      ymin = std::min(ymin, l);
      ymax = std::max(ymax, l);
    }
  }
  const bool empty = !std::isfinite(xmin);
  if (empty) {
    xmin = 0, xmax = 1, ymin = 0, ymax = 1;
  }
  if (xmax - xmin < 1e-12) xmin -= 0.5, xmax += 0.5;
  if (ymax - ymin < 1e-12) ymin -= 0.5, ymax += 0.5;
  auto xt = nice_ticks(xmin, xmax), yt = nice_ticks(ymin, ymax);
  if (!xt.empty()) xmin = std::min(xmin, xt.front()), xmax = std::max(xmax, xt.back());
  if (!yt.empty()) ymin = std::min(ymin, yt.front()), ymax = std::max(ymax, yt.back());
  auto px = [&](double x) { return area.x + (x - xmin) / (xmax - xmin) * area.width; };
  auto py = [&](double y) {
    return area.y + area.height - (y - ymin) / (ymax - ymin) * area.height;
  };

  const cv::Scalar grid(230, 230, 230), ink(40, 40, 40);
  const double xstep = xt.size() > 1 ? xt[1] - xt[0] : 1, ystep = yt.size() > 1 ? yt[1] - yt[0] : 1;
  for (double x : xt) {
    int X = static_cast<int>(std::lround(px(x)));
    cv::line(img, {X, area.y}, {X, area.y + area.height}, grid, 1);
    cv::line(img, {X, area.y + area.height}, {X, area.y + area.height + 5}, ink, 1);
    auto label = tick_label(x, xstep);
    int base = 0;
    auto sz = cv::getTextSize(label, font, 0.4, 1, &base);
    cv::putText(img, label, {X - sz.width / 2, area.y + area.height + 20}, font, 0.4, ink, 1,
                cv::LINE_AA);
  }
  for (double y : yt) {
    int Y = static_cast<int>(std::lround(py(y)));
    cv::line(img, {area.x, Y}, {area.x + area.width, Y}, grid, 1);
    cv::line(img, {area.x - 5, Y}, {area.x, Y}, ink, 1);
    auto label = tick_label(y, ystep);
    int base = 0;
    auto sz = cv::getTextSize(label, font, 0.4, 1, &base);
    cv::putText(img, label, {area.x - 8 - sz.width, Y + sz.height / 2}, font, 0.4, ink, 1,
                cv::LINE_AA);
  }
  cv::rectangle(img, area, ink, 1);
  for (double l : o.h_lines) {
    if (!std::isfinite(l)) continue;
    int Y = static_cast<int>(std::lround(py(l)));
    for (int X = area.x; X < area.x + area.width; X += 10) {
      cv::line(img, {X, Y}, {std::min(X + 5, area.x + area.width), Y}, cv::Scalar(60, 60, 200), 1);
    }
  }

  cv::Mat plot_area = img(area);
  for (std::size_t si = 0; si < series.size(); ++si) {
    const auto& s = series[si];
    const cv::Scalar c = kColours[si % std::size(kColours)];
    std::vector<cv::Point> run;
    auto flush = [&] {
      if (run.size() > 1) cv::polylines(plot_area, run, false, c, 2, cv::LINE_AA);
      run.clear();
    };
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!std::isfinite(s.x[i]) || !std::isfinite(s.y[i])) {
        flush();
        continue;
      }
      cv::Point p(static_cast<int>(std::lround(px(s.x[i]) - area.x)),
                  static_cast<int>(std::lround(py(s.y[i]) - area.y)));
      run.push_back(p);
      if (s.markers) cv::circle(plot_area, p, 3, c, -1, cv::LINE_AA);
    }
    flush();
  }

  int base = 0;
  if (!o.title.empty()) {
    auto sz = cv::getTextSize(o.title, font, 0.6, 1, &base);
    cv::putText(img, o.title, {(w - sz.width) / 2, 25}, font, 0.6, ink, 1, cv::LINE_AA);
  }
  if (!o.x_label.empty()) {
    auto sz = cv::getTextSize(o.x_label, font, 0.5, 1, &base);
    cv::putText(img, o.x_label, {area.x + (area.width - sz.width) / 2, h - 15}, font, 0.5, ink, 1,
                cv::LINE_AA);
  }
  if (!o.y_label.empty()) {
    auto sz = cv::getTextSize(o.y_label, font, 0.5, 1, &base);
    cv::Mat label(sz.height + base + 4, sz.width + 4, CV_8UC3, cv::Scalar(255, 255, 255));
    cv::putText(label, o.y_label, {2, sz.height + 1}, font, 0.5, ink, 1, cv::LINE_AA);
    cv::Mat rotated;
    cv::rotate(label, rotated, cv::ROTATE_90_COUNTERCLOCKWISE);
    int y0 = std::max(0, area.y + (area.height - rotated.rows) / 2);
    if (y0 + rotated.rows <= h && rotated.cols + 4 <= left)
      rotated.copyTo(img(cv::Rect(4, y0, rotated.cols, rotated.rows)));
  }
  if (series.size() > 1 || (series.size() == 1 && !series[0].label.empty())) {
    int y = area.y + 18;
    for (std::size_t si = 0; si < series.size(); ++si) {
      const cv::Scalar c = kColours[si % std::size(kColours)];
      auto sz = cv::getTextSize(series[si].label, font, 0.45, 1, &base);
      int x = area.x + area.width - sz.width - 40;
      cv::line(img, {x, y - 4}, {x + 24, y - 4}, c, 2, cv::LINE_AA);
      cv::putText(img, series[si].label, {x + 30, y}, font, 0.45, ink, 1, cv::LINE_AA);
      y += 18;
    }
  }
  if (empty) {
    cv::putText(img, "no data", {area.x + area.width / 2 - 30, area.y + area.height / 2}, font, 0.6,
                cv::Scalar(120, 120, 120), 1, cv::LINE_AA);
  }
  return img;
}

core::Status write_plot_png(const std::string& path, const std::vector<PlotSeries>& series,
                            const PlotOptions& options) {
  return write_png(path, render_plot(series, options));
}

}  // namespace semservo::tasks
