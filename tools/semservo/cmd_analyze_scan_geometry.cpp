// `semservo analyze scan-geometry IMAGE`: the external scan's calibration from one chessboard
// frame scanned without (or with a short) settle: the pixel size and the corrected half volts
// of the field at the magnification, the scan coils' time constant from the line-start
// compression, and the settle that leaves the first pixel within 0.05 px (docs/instruments.md,
// "Calibration procedure").
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <exception>
#include <fstream>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "cli.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/scan/scan_plan.hpp"
#include "semservo/vision/scan_geometry.hpp"

namespace semservo::cli {
namespace {

constexpr double kFirstPixelTolPx = 0.05;

struct GeometryArgs {
  std::string image, toml_out;
  double pitch_um = 0, half_x_v = 0, half_y_v = 0, dwell_ns = 0;
  double magnification = 0, settle_ns = 0, field_um_at_mag1 = 0;
};

struct GeometryResult {
  int width = 0, height = 0;
  double pixel_nm_x = 0, pixel_nm_y = 0;
  double half_x_v = 0, half_y_v = 0;
  double tau_us = 0, tau_rms_px = 0;
  int settle_samples = 0;
  double settle_ns = 0;
  double frame_error_px = 0;      ///< this frame: worst edge off the steady grid
  double predicted_error_px = 0;  ///< at the chosen settle (run-up), by the lag model
  int edges_x = 0, edges_y = 0;
};

void check_args(const GeometryArgs& a) {
  auto positive = [](double v, const char* name) {
    if (!(v > 0) || !std::isfinite(v))
      throw std::invalid_argument(std::string(name) + " must be > 0");
  };
  positive(a.pitch_um, "--pitch-um");
  positive(a.dwell_ns, "--dwell-ns");
  positive(a.magnification, "--magnification");
  positive(a.field_um_at_mag1, "--field-um-at-mag1");
  if (a.half_x_v == 0 || a.half_y_v == 0 || !std::isfinite(a.half_x_v) ||
      !std::isfinite(a.half_y_v))
    throw std::invalid_argument("--half-volts-x and --half-volts-y must be non-zero");
  if (a.settle_ns < 0 || !std::isfinite(a.settle_ns))
    throw std::invalid_argument("--settle-ns must be >= 0");
}

std::vector<vision::EdgeLine> edges_of(const cv::Mat& img, bool along_x) {
  vision::EdgeSearch es;
  es.row0 = 16;  // the frame's first lines start from the parked beam
  auto e = along_x ? vision::chessboard_edges_x(img, es) : vision::chessboard_edges_y(img, es);
  if (e.size() < 4)
    throw std::invalid_argument(std::string("found ") + std::to_string(e.size()) + " " +
                                (along_x ? "vertical" : "horizontal") +
                                " square edges, need >= 4: is this a chessboard frame?");
  return e;
}

GeometryResult measure(const GeometryArgs& a, const cv::Mat& img) {
  GeometryResult r;
  r.width = img.cols, r.height = img.rows;
  const auto ex = edges_of(img, true), ey = edges_of(img, false);
  r.edges_x = static_cast<int>(ex.size()), r.edges_y = static_cast<int>(ey.size());
  // The steady part of the line (right half): the line-start transient has died there.
  std::vector<vision::EdgeLine> steady;
  for (const auto& e : ex)
    if (e.pos_px >= r.width / 2.0) steady.push_back(e);
  if (steady.size() < 3)
    throw std::invalid_argument("fewer than 3 square edges in the line's right half");
  const double field_um = a.field_um_at_mag1 / a.magnification;
  const double px_um_x = vision::pixel_size_um(steady, a.pitch_um);
  const double px_um_y = vision::pixel_size_um(ey, a.pitch_um);
  r.pixel_nm_x = px_um_x * 1e3, r.pixel_nm_y = px_um_y * 1e3;
  r.half_x_v = vision::calibrated_half_v(a.half_x_v, r.width, px_um_x, field_um);
  r.half_y_v = vision::calibrated_half_v(a.half_y_v, r.height, px_um_y, field_um);
  // The reference: the steady grid over the whole line, as a scan with a long run-up shows it.
  std::vector<double> steady_px, all_px;
  for (const auto& e : steady) steady_px.push_back(e.pos_px);
  for (const auto& e : ex) all_px.push_back(e.pos_px);
  const vision::PitchFit grid = vision::fit_pitch(steady_px);
  std::vector<double> ref_px;
  for (double p = std::fmod(grid.offset_px, grid.spacing_px); p < r.width; p += grid.spacing_px)
    if (p >= 0) ref_px.push_back(p);
  vision::LineScan fast{r.width, static_cast<int>(std::lround(a.settle_ns / a.dwell_ns)),
                        a.dwell_ns, 1, false};
  vision::LineScan reference{r.width, 4 * r.width, a.dwell_ns, 1, true};
  const vision::TauFit tau = vision::fit_coil_tau(ref_px, reference, all_px, fast);
  r.tau_us = tau.tau_ns * 1e-3, r.tau_rms_px = tau.rms_px;
  r.settle_samples = vision::settle_samples_for(tau.tau_ns, a.dwell_ns, r.width, kFirstPixelTolPx);
  r.settle_ns = r.settle_samples * a.dwell_ns;
  for (double p : all_px) {
    const double n = std::round((p - grid.offset_px) / grid.spacing_px);
    r.frame_error_px =
        std::max(r.frame_error_px, std::abs(p - grid.offset_px - n * grid.spacing_px));
  }
  // The chosen settle's line: beam positions against a uniform lag.
  const auto pos = vision::lagged_pixel_positions(
      vision::LineScan{r.width, r.settle_samples, a.dwell_ns, 1, true}, tau.tau_ns);
  const double lag = static_cast<double>(r.width - 1) - pos.back();
  for (std::size_t i = 0; i < pos.size(); ++i)
    r.predicted_error_px =
        std::max(r.predicted_error_px, std::abs(pos[i] + lag - static_cast<double>(i)));
  return r;
}

void write_toml(const GeometryArgs& a, const GeometryResult& r) {
  scan::FieldCalibration cal;
  scan::FieldVolts v;
  v.half_x_v = r.half_x_v, v.half_y_v = r.half_y_v;
  cal.rows.push_back({a.magnification, v});
  std::ofstream f(a.toml_out);
  f << cal.to_toml();
  f.close();
  if (!f) throw std::runtime_error(a.toml_out + ": cannot write the calibration row");
}

void print_result(const GeometryArgs& a, const GeometryResult& r, bool json) {
  if (json) {
    nlohmann::json j{{"file", a.image},
                     {"width", r.width},
                     {"height", r.height},
                     {"magnification", a.magnification},
                     {"edges_x", r.edges_x},
                     {"edges_y", r.edges_y},
                     {"pixel_size_nm_x", r.pixel_nm_x},
                     {"pixel_size_nm_y", r.pixel_nm_y},
                     {"half_x_v", r.half_x_v},
                     {"half_y_v", r.half_y_v},
                     {"coil_tau_us", r.tau_us},
                     {"tau_fit_rms_px", r.tau_rms_px},
                     {"settle_samples", r.settle_samples},
                     {"settle_ns", r.settle_ns},
                     {"settle_run_up", true},
                     {"frame_geometry_error_px", r.frame_error_px},
                     {"predicted_geometry_error_px", r.predicted_error_px}};
    if (!a.toml_out.empty()) j["toml_out"] = a.toml_out;
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf(
        "%s (%dx%d, %d+%d edges) at %gx: pixel %.3f x %.3f nm; calibration row half_x_v = %.5f, "
        "half_y_v = %.5f; coil tau %.2f us (fit rms %.3f px); settle %d samples = %.0f ns "
        "(run-up) for <= %.2f px at the first pixel; geometry error across the line %.3f px in "
        "this frame, %.3f px predicted at that settle\n",
        a.image.c_str(), r.width, r.height, r.edges_x, r.edges_y, a.magnification, r.pixel_nm_x,
        r.pixel_nm_y, r.half_x_v, r.half_y_v, r.tau_us, r.tau_rms_px, r.settle_samples, r.settle_ns,
        kFirstPixelTolPx, r.frame_error_px, r.predicted_error_px);
  }
  std::fflush(stdout);
}

int run_scan_geometry(GeometryArgs a, bool json) {
  std::string why;
  try {
    check_args(a);
    auto img = io::read_image(a.image);
    if (!img) throw std::invalid_argument(img.error().message());
    if (img->channels() != 1) throw std::invalid_argument(a.image + ": not a grey image");
    const GeometryResult r = measure(a, *img);
    if (!a.toml_out.empty()) write_toml(a, r);
    print_result(a, r, json);
    return 0;
  } catch (const std::exception& e) {
    why = e.what();
  }
  std::fprintf(stderr, "semservo analyze scan-geometry: %s: %s\n", a.image.c_str(), why.c_str());
  if (json) std::printf("%s\n", nlohmann::json{{"file", a.image}, {"error", why}}.dump().c_str());
  return 1;
}

}  // namespace

void add_analyze_scan_geometry(CLI::App& analyze, Context& ctx) {
  auto args = std::make_shared<GeometryArgs>();
  CLI::App* c = analyze.add_subcommand(
      "scan-geometry",
      "external-scan calibration from a chessboard frame: pixel size, half volts, coil tau, "
      "settle");
  c->add_option("IMAGE", args->image, "chessboard frame scanned over the external scan")
      ->required();
  c->add_option("--pitch-um", args->pitch_um, "the chessboard's square side (um)")->required();
  c->add_option("--half-volts-x", args->half_x_v, "half volts the frame was scanned with (x)")
      ->required();
  c->add_option("--half-volts-y", args->half_y_v, "half volts the frame was scanned with (y)")
      ->required();
  c->add_option("--dwell-ns", args->dwell_ns, "pixel dwell of the frame (ns)")->required();
  c->add_option("--magnification", args->magnification, "magnification of the frame")
      ->default_val(1000);
  c->add_option("--settle-ns", args->settle_ns, "line settle (hold) the frame was scanned with")
      ->default_val(0);
  c->add_option("--field-um-at-mag1", args->field_um_at_mag1,
                "field width at magnification 1 (um; default [external_scan])");
  c->add_option("--toml-out", args->toml_out, "write the calibration row (TOML) here");
  c->add_flag("--json", ctx.json, "one JSON object");
  c->callback([args, &ctx] {
    if (args->field_um_at_mag1 == 0)
      args->field_um_at_mag1 = ctx.config.external_scan.field_width_um_at_mag1;
    ctx.exit_code = run_scan_geometry(*args, ctx.json);
  });
}

}  // namespace semservo::cli
