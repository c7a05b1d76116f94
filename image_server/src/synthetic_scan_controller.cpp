#include "semservo/image_server/synthetic_scan_controller.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <thread>

#include <fmt/format.h>
#include <opencv2/imgproc.hpp>

#include "semservo/image_server/backend.hpp"

namespace semservo::image_server {
using core::Errc;
using core::Error;

namespace {
constexpr int kTile = 256;
constexpr std::array<double, 3> kPeriodNm = {20000.0, 3000.0, 400.0};  // specimen feature scales
constexpr std::array<double, 3> kWeight = {0.45, 0.35, 0.20};
constexpr double kElectronC = 1.602176634e-19;

cv::Mat periodic_noise_tile(std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat t(kTile, kTile, CV_32F);
  rng.fill(t, cv::RNG::UNIFORM, 0.0, 1.0);
  // Blur a 3x3 mosaic and keep the centre so the tile stays seamless when wrapped.
  cv::Mat big;
  cv::repeat(t, 3, 3, big);
  cv::GaussianBlur(big, big, cv::Size(0, 0), 3.0);
  cv::Mat c = big(cv::Rect(kTile, kTile, kTile, kTile)).clone();
  cv::normalize(c, c, 0.0, 1.0, cv::NORM_MINMAX);
  return c;
}
}  // namespace

const std::map<std::string, double>& SyntheticScanController::defaults() {
  // Never destroyed: the scan thread may read it while the process exits.
  static const std::map<std::string, double>& d = *new std::map<std::string, double>{
      {"magnification", 5000},
      {"focus_step", 2048},
      {"wd_mm", 10},
      {"dwell_ns", 100},
      {"width", 512},
      {"height", 512},
      {"scan_x", 0},
      {"scan_y", 0},
      {"scan_w", 0},
      {"scan_h", 0},
      {"line_repeat", 1},
      {"frame_repeat", 1},
      {"scan_rotation_deg", 0},
      {"brightness", 50},
      {"contrast", 50},
      {"beam_kv", 10},
      {"probe_current_pa", 100},
      {"aperture_um", 30},
      {"stigmator_x", 0},
      {"stigmator_y", 0},
      {"beam_shift_x_um", 0},
      {"beam_shift_y_um", 0},
      {"scan_step", 1},
  };
  return d;
}

double SyntheticScanController::pixel_size_nm(double magnification, int width) {
  return 212.3e3 / magnification * 512.0 / std::max(1, width);
}

SyntheticScanController::SyntheticScanController(Options opts) : opts_(opts), rng_(opts.seed) {
  if (opts_.bit_depth != 8 && opts_.bit_depth != 16)
    throw std::invalid_argument(
        fmt::format("synthetic backend: bit depth {} is not 8 or 16", opts_.bit_depth));
  for (const auto& spec : hw::scan_param_specs()) {
    auto it = defaults().find(spec.name);
    params_[spec.name] = it != defaults().end() ? it->second : spec.min;
  }
  for (std::size_t i = 0; i < tiles_.size(); ++i)
    tiles_[i] = periodic_noise_tile(opts_.seed * 7919 + i);
}

core::Result<double> SyntheticScanController::get(std::string_view name) const {
  std::lock_guard lk(m_);
  auto it = params_.find(std::string(name));
  if (it == params_.end())
    return Error{Errc::not_found, fmt::format("unknown parameter '{}'", name)};
  return it->second;
}

core::Status SyntheticScanController::set(std::string_view name, double value) {
  const hw::ParamSpec* spec = hw::find_param_spec(name);
  if (!spec) return {Errc::not_found, fmt::format("unknown parameter '{}'", name)};
  if (auto st = hw::validate_param(*spec, value)) return st;
  std::lock_guard lk(m_);
  params_[spec->name] = value;
  ++generation_;
  return {};
}

std::uint64_t SyntheticScanController::settings_generation() const {
  std::lock_guard lk(m_);
  return generation_;
}

std::uint64_t SyntheticScanController::next_sequence() const {
  std::lock_guard lk(m_);
  return next_seq_;
}

void SyntheticScanController::interrupt() {
  interrupted_ = true;
  std::lock_guard lk(sleep_m_);
  sleep_cv_.notify_all();
}

cv::Mat SyntheticScanController::render(const std::map<std::string, double>& p, int w, int h,
                                        double pixel_nm, std::uint64_t seq) {
  const int full_w = static_cast<int>(p.at("width"));
  const int full_h = static_cast<int>(p.at("height"));
  const double th = p.at("scan_rotation_deg") * CV_PI / 180.0;
  const double c = std::cos(th), s = std::sin(th);
  // Frame pixel (x, y) samples the centre of the step x step raster cell at
  // (scan_x + step x, scan_y + step y); (a, b) is the first centre from the field centre, in frame
  // px.
  const double step = p.at("scan_step");
  const double a = (p.at("scan_x") + 0.5 * step - full_w / 2.0) / step;
  const double b = (p.at("scan_y") + 0.5 * step - full_h / 2.0) / step;
  const double shift_x_nm = p.at("beam_shift_x_um") * 1000.0;
  const double shift_y_nm = p.at("beam_shift_y_um") * 1000.0;

  cv::Mat spec(h, w, CV_32F, cv::Scalar(0));
  cv::Mat oct;
  for (std::size_t i = 0; i < tiles_.size(); ++i) {
    const double k = pixel_nm / kPeriodNm[i] * kTile;  // tile pixels per image pixel
    if (k > 4.0) {
      // Features much smaller than a pixel average out within the pixel.
      spec += kWeight[i] * 0.5;
      continue;
    }
    const double per_nm = kTile / kPeriodNm[i];
    cv::Matx23d M(k * c, -k * s, k * (c * a - s * b) + shift_x_nm * per_nm + kTile / 2.0,  //
                  k * s, k * c, k * (s * a + c * b) + shift_y_nm * per_nm + kTile / 2.0);
    cv::warpAffine(tiles_[i], oct, M, cv::Size(w, h), cv::INTER_LINEAR | cv::WARP_INVERSE_MAP,
                   cv::BORDER_WRAP);
    spec += kWeight[i] * oct;
  }
  // Sharpen the texture into particle-like features with edges.
  cv::Mat e;
  cv::exp(-(spec - 0.5) * 10.0, e);
  spec = 1.0 / (1.0 + e);

  // Beam: probe size from voltage, current and aperture; defocus and astigmatism add to it.
  const double probe_nm = 1.5 * std::sqrt(10.0 / p.at("beam_kv")) *
                          std::pow(p.at("probe_current_pa") / 100.0, 0.375) *
                          std::sqrt(p.at("aperture_um") / 30.0);
  const double defocus_nm =
      std::abs(p.at("focus_step") - opts_.best_focus_step) * opts_.defocus_nm_per_step;
  const double sx_nm = std::sqrt(probe_nm * probe_nm + defocus_nm * defocus_nm +
                                 std::pow(2.0 * p.at("stigmator_x"), 2));
  const double sy_nm = std::sqrt(probe_nm * probe_nm + defocus_nm * defocus_nm +
                                 std::pow(2.0 * p.at("stigmator_y"), 2));
  const double sx_px = std::min(25.0, sx_nm / pixel_nm), sy_px = std::min(25.0, sy_nm / pixel_nm);
  if (sx_px > 0.3 || sy_px > 0.3)
    cv::GaussianBlur(spec, spec, cv::Size(0, 0), std::max(sx_px, 0.3), std::max(sy_px, 0.3),
                     cv::BORDER_REFLECT);

  // Detector: offset and gain, then shot noise from the electrons collected per pixel.
  const double gain = p.at("contrast") / 50.0;
  const double offset = p.at("brightness") / 100.0;
  cv::Mat img = offset + gain * (spec - 0.5);
  const double electrons = p.at("probe_current_pa") * 1e-12 * p.at("dwell_ns") * 1e-9 *
                           p.at("line_repeat") * p.at("frame_repeat") / kElectronC;
  const double sigma = std::max(gain, 0.05) * 0.5 / std::sqrt(std::max(electrons, 1.0));
  cv::Mat noise(h, w, CV_32F);
  cv::RNG rng(opts_.seed * 1000003ULL + seq);
  rng.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  img += noise;
  cv::Mat out;
  const double full = opts_.bit_depth == 16 ? 65535.0 : 255.0;
  img.convertTo(out, opts_.bit_depth == 16 ? CV_16U : CV_8U, full);  // saturates to [0, full]
  return out;
}

core::Result<core::FramePtr> SyntheticScanController::acquire() {
  std::map<std::string, double> p;
  std::uint64_t seq = 0, gen = 0;
  {
    std::lock_guard lk(m_);
    p = params_;
    seq = next_seq_++;
    gen = generation_;
  }
  const int full_w = static_cast<int>(p["width"]), full_h = static_cast<int>(p["height"]);
  const int sx = static_cast<int>(p["scan_x"]), sy = static_cast<int>(p["scan_y"]);
  if (sx >= full_w || sy >= full_h)
    return Error{Errc::failed_precondition,
                 fmt::format("scan area offset ({}, {}) px lies outside the {}x{} px frame", sx, sy,
                             full_w, full_h)};
  const int area_w =
      p["scan_w"] > 0 ? std::min(static_cast<int>(p["scan_w"]), full_w - sx) : full_w - sx;
  const int area_h =
      p["scan_h"] > 0 ? std::min(static_cast<int>(p["scan_h"]), full_h - sy) : full_h - sy;
  // Scan step k: every k-th raster position, so the frame covers the same area with k-times larger
  // pixels.
  const int step = std::max(1, static_cast<int>(p["scan_step"]));
  const int w = (area_w + step - 1) / step, h = (area_h + step - 1) / step;
  const double pixel_nm = pixel_size_nm(p["magnification"], full_w) * step;
  const auto frame_ns =
      static_cast<std::int64_t>(p["dwell_ns"] * w * h * p["line_repeat"] * p["frame_repeat"]);

  auto f = std::make_shared<core::Frame>();
  auto& hd = f->header;
  hd.scan_start_ns = opts_.real_time ? wall_.now_ns() : virtual_clock_.now_ns();
  f->image = render(p, w, h, pixel_nm, seq);
  if (opts_.real_time) {
    // The beam takes frame_ns to scan; rendering counts as part of it.
    const auto end = std::chrono::system_clock::time_point(
        std::chrono::nanoseconds(hd.scan_start_ns + frame_ns));
    std::unique_lock lk(sleep_m_);
    sleep_cv_.wait_until(lk, end, [&] { return interrupted_.load(); });
    if (interrupted_) return Error{Errc::cancelled, "scan interrupted"};
    hd.scan_end_ns = hd.scan_start_ns + frame_ns;
  } else {
    virtual_clock_.advance_ns(frame_ns);
    hd.scan_end_ns = hd.scan_start_ns + frame_ns;
  }
  hd.sequence = seq;
  hd.width = w;
  hd.height = h;
  hd.bit_depth = opts_.bit_depth;
  hd.pixel_size_nm = pixel_nm;
  hd.dwell_ns = p["dwell_ns"];
  hd.magnification = p["magnification"];
  hd.wd_mm = p["wd_mm"];
  hd.focus_step = static_cast<int>(p["focus_step"]);
  hd.scan_rotation_deg = p["scan_rotation_deg"];
  hd.settings_generation = gen;
  hd.line_repeat = static_cast<int>(p["line_repeat"]);
  hd.frame_repeat = static_cast<int>(p["frame_repeat"]);
  hd.beam_kv = p["beam_kv"];
  hd.probe_current_pa = p["probe_current_pa"];
  hd.brightness = p["brightness"];
  hd.contrast = p["contrast"];
  hd.stigmator_x = p["stigmator_x"];
  hd.stigmator_y = p["stigmator_y"];
  hd.aperture_um = p["aperture_um"];
  hd.raster_width = full_w;
  hd.raster_height = full_h;
  hd.scan_x = sx;
  hd.scan_y = sy;
  hd.scan_w = static_cast<int>(p["scan_w"]);
  hd.scan_h = static_cast<int>(p["scan_h"]);
  hd.scan_step = step;
  hd.beam_shift_x_um = p["beam_shift_x_um"];
  hd.beam_shift_y_um = p["beam_shift_y_um"];
  return core::FramePtr(std::move(f));
}

Backend make_synthetic_backend(const BackendOptions& o) {
  SyntheticScanController::Options so;
  so.real_time = o.real_time;
  so.bit_depth = o.bit_depth;
  so.seed = o.seed;
  auto scan = std::make_unique<SyntheticScanController>(so);
  auto* raw = scan.get();
  Backend b;
  b.scan = std::move(scan);
  b.interrupt = [raw] { raw->interrupt(); };
  return b;
}

}  // namespace semservo::image_server
