#pragma once
/// Small line plots drawn with OpenCV (axes, ticks, labels, a legend, one or more series), so a
/// run's curves can be looked at without any plotting tool.
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"

namespace semservo::tasks {

struct PlotSeries {
  std::string label;
  std::vector<double> x, y;  ///< same length; non-finite points are skipped
  bool markers = false;      ///< draw each point as a small circle
};

struct PlotOptions {
  std::string title;
  std::string x_label;
  std::string y_label;
  int width_px = 800;
  int height_px = 500;
  std::vector<double> h_lines;  ///< horizontal reference lines (e.g. a threshold)
};

/// "Nice" tick positions covering [lo, hi] with about `target` ticks (1, 2, 5 x 10^k steps).
std::vector<double> nice_ticks(double lo, double hi, int target = 6);

/// Renders the plot as an 8-bit BGR image. Empty series give an empty, labelled frame.
cv::Mat render_plot(const std::vector<PlotSeries>& series, const PlotOptions& options);

/// Renders and writes a PNG.
core::Status write_plot_png(const std::string& path, const std::vector<PlotSeries>& series,
                            const PlotOptions& options);

}  // namespace semservo::tasks
