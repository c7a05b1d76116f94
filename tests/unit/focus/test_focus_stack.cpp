// Focus-stack scoring, local normalised variance, shape from focus and depth-from-focus helpers.
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <string>
#include <vector>

#include <catch2/catch.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/vision/depth_from_focus.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo_test/artimagen.hpp"
#include "synthetic_focus.hpp"

using namespace semservo;

namespace {

/// Texture blurred per pixel by sqrt(0.5^2 + (g |h - plane|)^2), interpolating between
/// pre-blurred levels: a depth-varying defocus.
cv::Mat defocused_view(const cv::Mat& tex, const cv::Mat& height_um, double plane_um,
                       double g_px_per_um) {
  static const std::vector<double> levels{0.5, 1, 1.5, 2, 3, 4, 5.5, 7, 9, 12, 16};
  std::vector<cv::Mat> blurred;
  for (double s : levels) {
    cv::Mat b;
    cv::GaussianBlur(tex, b, cv::Size(0, 0), s, s, cv::BORDER_REFLECT);
    blurred.push_back(b);
  }
  cv::Mat out(tex.size(), CV_32F);
  for (int r = 0; r < tex.rows; ++r)
    for (int c = 0; c < tex.cols; ++c) {
      const double d = g_px_per_um * std::abs(height_um.at<float>(r, c) - plane_um);
      const double s = std::min(std::sqrt(0.25 + d * d), levels.back());
      std::size_t k = 0;
      while (k + 2 < levels.size() && levels[k + 1] < s) ++k;
      const double t = std::clamp((s - levels[k]) / (levels[k + 1] - levels[k]), 0.0, 1.0);
      out.at<float>(r, c) = static_cast<float>((1 - t) * blurred[k].at<float>(r, c) +
                                               t * blurred[k + 1].at<float>(r, c));
    }
  return out;
}

}  // namespace

TEST_CASE("peak interpolation is exact for a Gaussian and a parabola", "[unit][focus]") {
  auto g = [](double x) { return 5 * std::exp(-0.5 * std::pow((x - 0.3) / 1.7, 2)); };
  CHECK(vision::interpolate_peak_offset(g(-1), g(0), g(1), vision::PeakInterpolation::gaussian) ==
        Approx(0.3).margin(1e-9));
  auto p = [](double x) { return 10 - std::pow(x + 0.2, 2); };
  CHECK(vision::interpolate_peak_offset(p(-1), p(0), p(1), vision::PeakInterpolation::parabola) ==
        Approx(-0.2).margin(1e-9));
  CHECK(vision::interpolate_peak_offset(1, 1, 1) == 0);
  CHECK(vision::interpolate_peak_offset(0, 2, -1) ==
        Approx(0.5 * (0 - -1) / (0 - 4 - 1)).margin(1e-12));
}

TEST_CASE("focus-stack scoring picks the sharpest image of a synthetic series", "[unit][focus]") {
  test::SyntheticFocus scene(10, 0.6, 3.0, 4, 128);
  std::vector<cv::Mat> stack;
  for (int s = 0; s < 21; ++s) stack.push_back(scene.frame(s));
  for (auto f : vision::all_sharpness_functions()) {
    if (f == vision::SharpnessFunction::range || f == vision::SharpnessFunction::entropy ||
        f == vision::SharpnessFunction::threshold_absolute_gradient)
      continue;  // histogram functions and the thresholded gradient are not peaked on noise
    const auto r = vision::score_focus_stack(stack, f);
    INFO(vision::to_string(f));
    CHECK(std::abs(r.best_index - 10) <= 1);
  }
  const auto nv = vision::score_focus_stack(stack);
  CHECK(nv.best_index == 10);
  CHECK(nv.best_index_interpolated == Approx(10).margin(0.3));
  CHECK_THROWS_AS(vision::score_focus_stack({}), std::invalid_argument);
  std::vector<cv::Mat> mixed{stack[0], cv::Mat(10, 10, CV_8UC1, cv::Scalar(3))};
  CHECK_THROWS_AS(vision::score_focus_stack(mixed), std::invalid_argument);
  // A 16-bit copy of the most blurred frame would score 257x and win: mixed depths are refused.
  REQUIRE(stack[0].depth() == CV_8U);
  cv::Mat deep;
  stack[0].convertTo(deep, CV_16U, 257.0);
  std::vector<cv::Mat> depths = stack;
  depths.push_back(deep);
  CHECK_THROWS_WITH(vision::score_focus_stack(depths),
                    Catch::Contains("image 21 is 16-bit, the first is 8-bit"));
  CHECK_THROWS_WITH(vision::shape_from_focus(depths, std::vector<double>(depths.size(), 1.0)),
                    Catch::Contains("16-bit"));
}

TEST_CASE("focus-stack scoring picks the sharpest Artimagen image", "[unit][focus]") {
  const std::filesystem::path dir = semservo::test::artimagen_dir("focus");
  if (!std::filesystem::exists(dir / "focus_01.png")) {
    WARN("Artimagen focus series not found at " << dir.string() << "; skipped");
    return;
  }
  std::vector<cv::Mat> stack;
  for (int s = 1; s <= 21; ++s) {
    char name[32];
    std::snprintf(name, sizeof name, "focus_%02d.png", s);
    stack.push_back(cv::imread((dir / name).string(), cv::IMREAD_GRAYSCALE));
  }
  const auto r = vision::score_focus_stack(stack);
  CHECK(r.best_index == 10);                                    // step 11, sigma 0 in truth.csv
  CHECK(r.best_index_interpolated == Approx(10).margin(0.25));  // symmetric series
}

TEST_CASE("local normalised variance follows eq. 4.25", "[unit][focus]") {
  cv::Mat im(20, 20, CV_8UC1);
  cv::randu(im, 10, 200);
  const cv::Mat lnv = vision::local_normalized_variance(im, 5);
  const cv::Mat win = im(cv::Rect(6, 8, 5, 5));  // centred on (8, 10)
  cv::Scalar mean, sd;
  cv::meanStdDev(win, mean, sd);
  CHECK(lnv.at<float>(10, 8) == Approx(sd[0] * sd[0] / mean[0]).epsilon(1e-4));
  CHECK(cv::countNonZero(
            vision::local_normalized_variance(cv::Mat(9, 9, CV_8UC1, cv::Scalar(7)), 3)) == 0);
  CHECK_THROWS_AS(vision::local_normalized_variance(im, 4), std::invalid_argument);
}

TEST_CASE("smooth surface fit reproduces a smooth surface from sparse samples", "[unit][focus]") {
  cv::Mat z(150, 200, CV_32F), mask(150, 200, CV_8U, cv::Scalar(0));
  cv::RNG rng(3);
  for (int r = 0; r < z.rows; ++r)
    for (int c = 0; c < z.cols; ++c) {
      z.at<float>(r, c) =
          static_cast<float>(0.002 * (c - 100) * (c - 100) + 0.5 * r + 20 * std::sin(r / 40.0));
      if (rng.uniform(0.0, 1.0) < 0.3) mask.at<std::uint8_t>(r, c) = 255;
    }
  mask(cv::Rect(60, 40, 50, 50)).setTo(0);  // a hole the fit must bridge
  const cv::Mat fit = vision::fit_smooth_surface(z, mask, 0.05, 4);
  cv::Mat diff = fit - z;
  const double rms = std::sqrt(cv::mean(diff.mul(diff))[0]);
  double lo, hi;
  cv::minMaxLoc(z, &lo, &hi);
  CHECK(rms < 0.01 * (hi - lo));
  CHECK_THROWS_AS(vision::fit_smooth_surface(z, cv::Mat::zeros(z.size(), CV_8U)),
                  std::invalid_argument);
}

// A 3000-high cliff (a gripper finger over the stage) in noisy samples: plain least squares
// smears it over several grid nodes; the robust penalty keeps it a cliff and still smooths the
// noise on either side.
TEST_CASE("edge-preserving surface fit keeps a cliff that plain least squares smears",
          "[unit][focus]") {
  cv::Mat z(120, 160, CV_32F), noisy(120, 160, CV_32F), mask(120, 160, CV_8U, cv::Scalar(255));
  cv::RNG rng(5);
  for (int r = 0; r < z.rows; ++r)
    for (int c = 0; c < z.cols; ++c) {
      z.at<float>(r, c) = c >= 70 ? 3000.f : 0.f;
      noisy.at<float>(r, c) = z.at<float>(r, c) + static_cast<float>(rng.gaussian(100));
    }
  // Away from the grid cell holding the cliff (a bilinear cell cannot be sharper than its 4 px).
  cv::Mat away(z.size(), CV_8U, cv::Scalar(255));
  away.colRange(64, 76).setTo(0);
  auto rms = [&](const cv::Mat& fit, const cv::Mat& where) {
    cv::Mat d = fit - z;
    return std::sqrt(cv::mean(d.mul(d), where)[0]);
  };
  const cv::Mat plain = vision::fit_smooth_surface(noisy, mask, 2.0, 4);
  const cv::Mat robust = vision::fit_smooth_surface(noisy, mask, 2.0, 4, 300.0);
  INFO("plain " << rms(plain, mask) << " (" << rms(plain, away)
                << " away from the cliff), edge-preserving " << rms(robust, mask) << " ("
                << rms(robust, away) << ")");
  CHECK(rms(robust, mask) < 0.7 * rms(plain, mask));
  CHECK(rms(robust, away) < 0.5 * rms(plain, away));
  CHECK(rms(robust, away) < 50);  // half the noise of one sample
  CHECK_THROWS_AS(vision::fit_smooth_surface(noisy, mask, 2.0, 4, -1.0), std::invalid_argument);
}

TEST_CASE("shape from focus recovers a stepped, sloped scene within a fraction of the WD step",
          "[unit][focus]") {
  const int n = 160;
  const cv::Mat tex = test::make_texture(n, 9, 110, 40);
  cv::Mat h(n, n, CV_32F);
  for (int r = 0; r < n; ++r)
    for (int c = 0; c < n; ++c)
      h.at<float>(r, c) =
          static_cast<float>(500 + 2.0 * c + ((r > 50 && r < 110 && c > 30) ? 900 : 0));
  const double step_um = 300, g = 0.008;  // 2.4 px blur one WD step away
  std::vector<cv::Mat> stack;
  std::vector<double> wd_um;
  for (int k = 0; k < 9; ++k) {
    const double plane = k * step_um;
    cv::Mat v = defocused_view(tex, h, plane, g);
    cv::Mat noise(v.size(), CV_32F);
    cv::randn(noise, 0, 2.0);
    cv::Mat im;
    cv::Mat(v + noise).convertTo(im, CV_8U);
    stack.push_back(im);
    wd_um.push_back(23700 - plane);
  }
  const auto res = vision::shape_from_focus(stack, wd_um);
  REQUIRE(res.height_um.type() == CV_32FC1);
  CHECK(res.valid_fraction > 0.5);
  // Heights come out relative to the deepest plane (plane 0 here), so they compare directly.
  cv::Mat diff = res.height_um - h;
  cv::Mat interior = cv::Mat::zeros(h.size(), CV_8U);
  interior(cv::Rect(8, 8, n - 16, n - 16)).setTo(255);
  const double rms = std::sqrt(cv::mean(diff.mul(diff), interior)[0]);
  INFO("RMS height error " << rms << " um, valid " << res.valid_fraction);
  CHECK(rms < 0.5 * step_um);
  CHECK_THROWS_AS(vision::shape_from_focus({stack[0], stack[1]}, {1, 2}), std::invalid_argument);
  CHECK_THROWS_AS(vision::shape_from_focus(stack, {1, 2, 3}), std::invalid_argument);
}

TEST_CASE("regions of interest from thresholding and watershed", "[unit][focus]") {
  cv::Mat im(200, 200, CV_8UC1, cv::Scalar(30));
  cv::rectangle(im, cv::Rect(20, 30, 60, 40), cv::Scalar(200), cv::FILLED);
  cv::rectangle(im, cv::Rect(110, 120, 70, 50), cv::Scalar(180), cv::FILLED);
  const auto rois = vision::rois_from_threshold(im);
  REQUIRE(rois.size() == 2);
  CHECK(rois[0].box == cv::Rect(110, 120, 70, 50));  // larger first
  CHECK(rois[1].box == cv::Rect(20, 30, 60, 40));
  CHECK(rois[0].area_px == Approx(3500).epsilon(0.01));  // the opening rounds the corners
  const auto dark = vision::rois_from_threshold(im, 100, true, 1000);
  REQUIRE(dark.size() == 1);  // the background
  cv::Mat two(200, 200, CV_8UC1, cv::Scalar(20));
  cv::circle(two, {70, 100}, 40, cv::Scalar(220), cv::FILLED);
  cv::circle(two, {135, 100}, 40, cv::Scalar(220), cv::FILLED);  // touching discs
  const cv::Mat labels = vision::watershed_labels(two, 0.7);
  const auto regions = vision::rois_from_labels(labels, two, 500);
  CHECK(regions.size() == 2);
}

TEST_CASE("depth of focus and inter-object depth (eq. 4.1, 4.2, 4.24)", "[unit][focus]") {
  CHECK(vision::beam_semi_angle_rad(50, 10) == Approx(2.5e-3).epsilon(1e-5));
  // 300x on 512 px: 0.7077 um pixels; aperture 70 um at 23.7 mm (thesis 4.3.1)
  CHECK(vision::depth_of_focus_um(212.3 / 300, 70, 23.7) ==
        Approx(0.70767 * 2 * 23700 / 70).epsilon(1e-4));
  const auto d = vision::inter_object_depth(10.2, 7.1, 60, 80);
  CHECK(d.z_io_um == Approx(3100));
  CHECK(d.uncertainty_um == Approx(50));
  CHECK_THROWS_AS(vision::depth_of_focus_um(0.5, 0, 10), std::invalid_argument);
}

// Thesis 4.3.2: per region, pixels whose index strays from the index most pixels of the region
// have are rejected. Two flat regions (left at plane 2, right at plane 6) and, inside the left
// one, a 16 x 16 patch at plane 6: a "wrong" height the median filter cannot remove (it is wider
// than the kernel). With the left half one region and a tolerance of 1 step, the patch goes.
TEST_CASE("the per-region mode threshold rejects pixels away from their region's mode",
          "[unit][focus]") {
  const int n = 120;
  const cv::Mat tex = test::make_texture(n, 5, 110, 40);
  cv::Mat h(n, n, CV_32F);
  const cv::Rect patch(24, 52, 16, 16);
  for (int r = 0; r < n; ++r)
    for (int c = 0; c < n; ++c)
      h.at<float>(r, c) = (c >= n / 2 || patch.contains({c, r})) ? 1200.f : 400.f;
  std::vector<cv::Mat> stack;
  std::vector<double> wd_um;
  for (int k = 0; k < 9; ++k) {
    cv::Mat v = defocused_view(tex, h, k * 200.0, 0.012), im;
    v.convertTo(im, CV_8U);
    stack.push_back(im);
    wd_um.push_back(20000 - k * 200.0);
  }
  vision::ShapeFromFocusOptions o;  // per-pixel measure: the patch keeps its own height
  o.fit_surface = false;
  o.aggregate_window = 1;
  o.edge_snap_px = 0;
  o.edge_erosion_px = 0;
  const auto plain = vision::shape_from_focus(stack, wd_um, o);
  const cv::Rect core(patch.x + 4, patch.y + 4, patch.width - 8, patch.height - 8);
  const cv::Rect left_plane(4, 4, 40, 40);
  // Without labels the patch is a valid height of its own (about plane 6).
  CHECK(cv::countNonZero(plain.valid(core)) > core.area() / 2);
  CHECK(cv::mean(plain.index_map(core))[0] == Approx(6).margin(0.5));
  o.region_labels = cv::Mat(n, n, CV_32SC1, cv::Scalar(2));
  o.region_labels(cv::Rect(0, 0, n / 2, n)).setTo(1);
  o.mode_tolerance_steps = 1.0;
  const auto moded = vision::shape_from_focus(stack, wd_um, o);
  CHECK(cv::countNonZero(moded.valid(core)) == 0);
  // The rest of the region sits at its mode and stays (bar a few per-pixel strays).
  CHECK(cv::countNonZero(moded.valid(left_plane)) >=
        0.95 * cv::countNonZero(plain.valid(left_plane)));
  CHECK(cv::mean(moded.index_map(left_plane))[0] == Approx(2).margin(0.5));
  // Labels of the wrong type or size are refused.
  o.region_labels = cv::Mat(n, n, CV_8UC1, cv::Scalar(1));
  CHECK_THROWS_AS(vision::shape_from_focus(stack, wd_um, o), std::invalid_argument);
}

TEST_CASE("the aperture of eq. 4.2 for a shape-from-focus depth step", "[unit][focus]") {
  const std::vector<double> apertures{100, 30, 70, 50};  // any order
  // D = 2 delta Z / A: 1 um pixels at 8.5 mm give 567 um at 30 um, 340 at 50, 243 at 70.
  CHECK(vision::aperture_for_depth_step_um(1.0, 8.5, 1500, apertures) == 30);  // 567 <= 600
  CHECK(vision::aperture_for_depth_step_um(1.0, 8.5, 900, apertures) == 50);   // 340 <= 360
  CHECK(vision::aperture_for_depth_step_um(1.0, 8.5, 700, apertures) == 70);   // 243 <= 280
  CHECK(vision::aperture_for_depth_step_um(1.0, 8.5, 300, apertures) == 100);  // none: largest
  const double a = vision::aperture_for_depth_step_um(1.0, 8.5, 900, apertures, 0.8);
  CHECK(vision::depth_of_focus_um(1.0, a, 8.5) <= 0.8 * 900);
  CHECK_THROWS_AS(vision::aperture_for_depth_step_um(1.0, 8.5, 300, {}), std::invalid_argument);
  CHECK_THROWS_AS(vision::aperture_for_depth_step_um(1.0, 8.5, 0, apertures),
                  std::invalid_argument);
}
