#pragma once
/// Simple line plots drawn with OpenCV (axes, ticks, labels, legend) for the quality
/// experiments' PNG figures.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace semservo::experiments {

struct Series {
  std::string label;
  std::vector<double> x, y;
  cv::Scalar colour{200, 60, 20};
  bool markers = true;
  bool line = true;
};

struct PlotSpec {
  std::string title, x_label, y_label;
  int width = 900, height = 560;
  bool log_x = false;
  std::optional<double> y_min, y_max;
  enum class Corner { upper_right, lower_right, lower_left, upper_left };
  Corner legend = Corner::upper_right;
};

inline const std::vector<cv::Scalar>& palette() {
  static const std::vector<cv::Scalar> p = {{180, 90, 20},  {30, 30, 200}, {40, 150, 40},
                                            {160, 40, 160}, {0, 140, 230}, {120, 120, 0},
                                            {90, 90, 90}};
  return p;
}

/// "Nice" tick step for a range: 1, 2 or 5 times a power of ten.
inline double nice_step(double range, int target_ticks) {
  const double raw = range / std::max(1, target_ticks);
  const double p = std::pow(10.0, std::floor(std::log10(raw)));
  for (double m : {1.0, 2.0, 5.0, 10.0}) {
    if (m * p >= raw) return m * p;
  }
  return 10 * p;
}

inline std::string tick_text(double v, double step) {
  char buf[32];
  if (std::abs(v) < step * 1e-6) v = 0;
  const int decimals = step >= 1 ? 0 : int(std::ceil(-std::log10(step)));
  std::snprintf(buf, sizeof buf, "%.*f", std::min(decimals, 4), v);
  return buf;
}

/// Draws the series and writes a PNG; returns false if the file could not be written.
inline bool line_plot(const std::string& path, const PlotSpec& spec,
                      const std::vector<Series>& series) {
  cv::Mat img(spec.height, spec.width, CV_8UC3, cv::Scalar(255, 255, 255));
  const int left = 90, right = 30, top = 50, bottom = 70;
  const cv::Rect area(left, top, spec.width - left - right, spec.height - top - bottom);
  auto tx = [&](double x) { return spec.log_x ? std::log10(std::max(x, 1e-300)) : x; };
  double x0 = std::numeric_limits<double>::max(), x1 = -x0, y0 = x0, y1 = -x0;
  for (const auto& s : series) {
    for (std::size_t i = 0; i < s.x.size() && i < s.y.size(); ++i) {
      if (!std::isfinite(s.x[i]) || !std::isfinite(s.y[i])) continue;
      x0 = std::min(x0, tx(s.x[i]));
      x1 = std::max(x1, tx(s.x[i]));
      y0 = std::min(y0, s.y[i]);
      y1 = std::max(y1, s.y[i]);
    }
  }
  if (x0 > x1) x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  if (spec.y_min) y0 = *spec.y_min;
  if (spec.y_max) y1 = *spec.y_max;
  if (x1 - x0 < 1e-12) x0 -= 0.5, x1 += 0.5;
  if (y1 - y0 < 1e-12) y0 -= 0.5, y1 += 0.5;
  const double ypad = 0.05 * (y1 - y0);
  if (!spec.y_min) y0 -= ypad;
  if (!spec.y_max) y1 += ypad;
  auto px = [&](double x) {
    return area.x + int(std::lround((tx(x) - x0) / (x1 - x0) * area.width));
  };
  auto py = [&](double y) {
    return area.y + area.height - int(std::lround((y - y0) / (y1 - y0) * area.height));
  };
  const auto font = cv::FONT_HERSHEY_SIMPLEX;
  const cv::Scalar black(0, 0, 0), grid(225, 225, 225);
  // Ticks and grid.
  const double ys = nice_step(y1 - y0, 6);
  for (double v = std::ceil(y0 / ys) * ys; v <= y1 + 1e-9 * ys; v += ys) {
    const int y = py(v);
    cv::line(img, {area.x, y}, {area.x + area.width, y}, grid, 1);
    cv::line(img, {area.x - 5, y}, {area.x, y}, black, 1);
    const std::string t = tick_text(v, ys);
    int base = 0;
    const auto sz = cv::getTextSize(t, font, 0.45, 1, &base);
    cv::putText(img, t, {area.x - 8 - sz.width, y + sz.height / 2}, font, 0.45, black, 1,
                cv::LINE_AA);
  }
  if (spec.log_x) {
    for (int e = int(std::floor(x0)); e <= int(std::ceil(x1)); ++e) {
      for (int m = 1; m < 10; ++m) {
        const double lv = e + std::log10(double(m));
        if (lv < x0 - 1e-9 || lv > x1 + 1e-9) continue;
        const int x = area.x + int(std::lround((lv - x0) / (x1 - x0) * area.width));
        cv::line(img, {x, area.y}, {x, area.y + area.height},
                 m == 1 ? grid : cv::Scalar(242, 242, 242), 1);
        cv::line(img, {x, area.y + area.height}, {x, area.y + area.height + (m == 1 ? 6 : 3)},
                 black, 1);
        if (m == 1 || m == 2 || m == 5) {
          const std::string t = tick_text(std::pow(10.0, lv), std::pow(10.0, std::min(0, e)));
          const auto sz = cv::getTextSize(t, font, 0.45, 1, nullptr);
          cv::putText(img, t, {x - sz.width / 2, area.y + area.height + 22}, font, 0.45, black, 1,
                      cv::LINE_AA);
        }
      }
    }
  } else {
    const double xs = nice_step(x1 - x0, 8);
    for (double v = std::ceil(x0 / xs) * xs; v <= x1 + 1e-9 * xs; v += xs) {
      const int x = px(v);
      cv::line(img, {x, area.y}, {x, area.y + area.height}, grid, 1);
      cv::line(img, {x, area.y + area.height}, {x, area.y + area.height + 5}, black, 1);
      const std::string t = tick_text(v, xs);
      const auto sz = cv::getTextSize(t, font, 0.45, 1, nullptr);
      cv::putText(img, t, {x - sz.width / 2, area.y + area.height + 22}, font, 0.45, black, 1,
                  cv::LINE_AA);
    }
  }
  cv::rectangle(img, area, black, 1);
  // Data.
  for (const auto& s : series) {
    std::vector<cv::Point> pts;
    for (std::size_t i = 0; i < s.x.size() && i < s.y.size(); ++i) {
      if (std::isfinite(s.x[i]) && std::isfinite(s.y[i])) pts.push_back({px(s.x[i]), py(s.y[i])});
    }
    cv::Mat& roi = img;  // lines are clipped to the plot area below
    if (s.line && pts.size() > 1) {
      for (std::size_t i = 1; i < pts.size(); ++i) {
        cv::Point a = pts[i - 1], b = pts[i];
        if (cv::clipLine(area, a, b)) cv::line(roi, a, b, s.colour, 2, cv::LINE_AA);
      }
    }
    if (s.markers) {
      for (const auto& p : pts) {
        if (area.contains(p)) cv::circle(roi, p, 3, s.colour, cv::FILLED, cv::LINE_AA);
      }
    }
  }
  // Labels.
  {
    const auto sz = cv::getTextSize(spec.title, font, 0.65, 1, nullptr);
    cv::putText(img, spec.title, {(spec.width - sz.width) / 2, 30}, font, 0.65, black, 1,
                cv::LINE_AA);
    const auto xs = cv::getTextSize(spec.x_label, font, 0.55, 1, nullptr);
    cv::putText(img, spec.x_label, {area.x + (area.width - xs.width) / 2, spec.height - 18}, font,
                0.55, black, 1, cv::LINE_AA);
    const auto ysz = cv::getTextSize(spec.y_label, font, 0.55, 1, nullptr);
    cv::Mat label(ysz.height + 12, ysz.width + 4, CV_8UC3, cv::Scalar(255, 255, 255));
    cv::putText(label, spec.y_label, {2, ysz.height + 2}, font, 0.55, black, 1, cv::LINE_AA);
    cv::Mat rotated;
    cv::rotate(label, rotated, cv::ROTATE_90_COUNTERCLOCKWISE);
    const int ry = std::max(0, area.y + (area.height - rotated.rows) / 2);
    if (ry + rotated.rows <= img.rows)
      rotated.copyTo(img(cv::Rect(8, ry, rotated.cols, rotated.rows)));
  }
  // Legend.
  int lw = 0;
  for (const auto& s : series)
    lw = std::max(lw, cv::getTextSize(s.label, font, 0.45, 1, nullptr).width);
  const bool lower =
      spec.legend == PlotSpec::Corner::lower_right || spec.legend == PlotSpec::Corner::lower_left;
  const bool leftside =
      spec.legend == PlotSpec::Corner::lower_left || spec.legend == PlotSpec::Corner::upper_left;
  int ly = lower ? area.y + area.height - int(series.size()) * 20 - 10 : area.y + 10;
  if (series.size() > 1 || (!series.empty() && !series[0].label.empty())) {
    const int lx = leftside ? area.x + 16 : area.x + area.width - lw - 50;
    cv::rectangle(img, cv::Rect(lx - 6, ly - 4, lw + 50, int(series.size()) * 20 + 6),
                  cv::Scalar(255, 255, 255), cv::FILLED);
    cv::rectangle(img, cv::Rect(lx - 6, ly - 4, lw + 50, int(series.size()) * 20 + 6), grid, 1);
    for (const auto& s : series) {
      if (s.line) cv::line(img, {lx, ly + 8}, {lx + 28, ly + 8}, s.colour, 2, cv::LINE_AA);
      if (s.markers) cv::circle(img, {lx + 14, ly + 8}, 3, s.colour, cv::FILLED, cv::LINE_AA);
      cv::putText(img, s.label, {lx + 36, ly + 13}, font, 0.45, black, 1, cv::LINE_AA);
      ly += 20;
    }
  }
  return cv::imwrite(path, img);
}

}  // namespace semservo::experiments
