#include <catch2/catch.hpp>

#include <filesystem>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/plot.hpp"

using namespace semservo;
using namespace semservo::io;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / ("semservo-plot-" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

/// Pixels of `img` within `r` near the colour `bgr`.
int coloured(const cv::Mat& img, cv::Rect r, cv::Scalar bgr) {
  cv::Mat mask;
  cv::inRange(img(r), bgr - cv::Scalar(30, 30, 30), bgr + cv::Scalar(30, 30, 30), mask);
  return cv::countNonZero(mask);
}

}  // namespace

TEST_CASE("plot ticks are round numbers covering the range", "[unit][io][plot]") {
  auto t = nice_ticks(0.13, 9.7, 5);
  REQUIRE(t.size() >= 4);
  CHECK(t.front() == Approx(0.0).margin(1e-12));
  CHECK(t.back() == Approx(10.0));
  CHECK(t[1] - t[0] == Approx(2.0));
  auto s = nice_ticks(-0.031, 0.042, 6);
  CHECK(s[1] - s[0] == Approx(0.01));
  CHECK(nice_ticks(5, 5).size() >= 2);  // a flat series still gets an axis
}

TEST_CASE("plots draw the series where the data is", "[unit][io][plot]") {
  PlotSeries rising{"rising", {0, 1, 2, 3}, {0, 1, 2, 3}};
  cv::Mat img = render_plot({rising}, {"t", "x", "y", 400, 300, {}});
  REQUIRE(img.type() == CV_8UC3);
  // The first colour must appear near the bottom-left and the top-right of the plot area (90,
  // 50, 280 x 180), and not in its top-left corner (the legend goes where it hides no data).
  const cv::Scalar first = plot_palette()[0];
  CHECK(coloured(img, {80, 200, 60, 40}, first) > 0);
  CHECK(coloured(img, {300, 40, 80, 40}, first) > 0);
  CHECK(coloured(img, {82, 42, 60, 40}, first) == 0);
  TempDir d;
  REQUIRE_FALSE(write_plot_png((d.path / "p.png").string(), {rising}, {}));
  CHECK(cv::imread((d.path / "p.png").string()).cols == 800);
}

TEST_CASE("a fixed y range clips the curve and a log x axis takes decades", "[unit][io][plot]") {
  PlotSeries s{
      .label = "", .x = {1, 10, 100, 1000}, .y = {0, 5, 20, 5}, .colour = cv::Scalar(0, 0, 255)};
  PlotOptions o{
      .title = "t", .width_px = 400, .height_px = 300, .log_x = true, .y_min = 0, .y_max = 10};
  cv::Mat img = render_plot({s}, o);
  // Area (90, 50, 280 x 180): x = 10 and 100 sit at a third and two thirds of the width; y = 20 is
  // off the top, so nothing is drawn above the area.
  CHECK(coloured(img, {0, 0, 400, 50}, cv::Scalar(0, 0, 255)) == 0);
  CHECK(coloured(img, {90 + 93 - 3, 50 + 90 - 3, 7, 7}, cv::Scalar(0, 0, 255)) > 0);
  // Non-positive x cannot go on a log axis and is skipped, not drawn at the left edge.
  PlotSeries bad{.x = {-1, 0}, .y = {1, 2}};
  cv::Mat none = render_plot({bad}, o);
  CHECK(coloured(none, {91, 51, 278, 178}, plot_palette()[0]) == 0);
}
