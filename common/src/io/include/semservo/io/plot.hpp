#pragma once
/// Small line plots drawn with OpenCV (axes, ticks, labels, a legend, one or more series), so
/// run curves and the experiments' figures can be looked at without any plotting tool.
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"

namespace semservo::io {

struct PlotSeries {
  std::string label{};
  std::vector<double> x{}, y{};        ///< same length; a non-finite point breaks the line
  bool markers = false;                ///< draw each point as a small disc
  bool line = true;                    ///< join the points
  std::optional<cv::Scalar> colour{};  ///< BGR; default: plot_palette() by series index
};

enum class LegendCorner { upper_right, lower_right, lower_left, upper_left };

struct PlotOptions {
  std::string title{};
  std::string x_label{};
  std::string y_label{};
  int width_px = 800;
  int height_px = 500;
  std::vector<double> h_lines{};           ///< horizontal reference lines (e.g. a threshold)
  bool log_x = false;                      ///< decades on x (positive x only)
  std::optional<double> y_min{}, y_max{};  ///< fixed y range; default: the data's, on nice ticks
  std::optional<LegendCorner> legend{};    ///< default: the corner that hides the least data
};

/// The series colours (BGR), in order.
const std::vector<cv::Scalar>& plot_palette();

/// "Nice" tick positions covering [lo, hi] with about `target` ticks (1, 2, 5 x 10^k steps).
std::vector<double> nice_ticks(double lo, double hi, int target = 6);

/// Renders the plot as an 8-bit BGR image. Empty series give an empty, labelled frame.
cv::Mat render_plot(const std::vector<PlotSeries>& series, const PlotOptions& options);

/// Renders and writes a PNG (io::write_png).
core::Status write_plot_png(const std::string& path, const std::vector<PlotSeries>& series,
                            const PlotOptions& options);

}  // namespace semservo::io
