#include "semservo/sim/world.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <thread>
#include <utility>

#include "semservo/core/clock.hpp"
#include "semservo/hw/scan_controller.hpp"
#include "semservo/sim/random.hpp"

namespace semservo::sim {
namespace {

constexpr double kPixelUmAtMag1 = 212.3;  // pixel size (um) x magnification at 512 px width
constexpr double kElectronC = 1.602176634e-19;
constexpr double kDeg = M_PI / 180.0;

struct Settings {
  double magnification = 10000, focus_step = 0, dwell_ns = 360;
  double width = 512, height = 512, scan_x = 0, scan_y = 0, scan_w = 0, scan_h = 0, scan_step = 1;
  double line_repeat = 1, frame_repeat = 1, scan_rotation_deg = 0;
  double brightness = 50, contrast = 50, beam_kv = 15, probe_current_pa = 20, aperture_um = 50;
  double stigmator_x = 0, stigmator_y = 0, beam_shift_x_um = 0, beam_shift_y_um = 0;
  double bit_depth = 8;
  double focus_pos = 0;  ///< continuous lens setting: focus_step, or the fine value set via wd_mm

  double* field(std::string_view n) {
    const std::pair<const char*, double*> table[] = {
        {"magnification", &magnification},
        {"focus_step", &focus_step},
        {"dwell_ns", &dwell_ns},
        {"width", &width},
        {"height", &height},
        {"scan_x", &scan_x},
        {"scan_y", &scan_y},
        {"scan_w", &scan_w},
        {"scan_h", &scan_h},
        {"scan_step", &scan_step},
        {"line_repeat", &line_repeat},
        {"frame_repeat", &frame_repeat},
        {"scan_rotation_deg", &scan_rotation_deg},
        {"brightness", &brightness},
        {"contrast", &contrast},
        {"beam_kv", &beam_kv},
        {"probe_current_pa", &probe_current_pa},
        {"aperture_um", &aperture_um},
        {"stigmator_x", &stigmator_x},
        {"stigmator_y", &stigmator_y},
        {"beam_shift_x_um", &beam_shift_x_um},
        {"beam_shift_y_um", &beam_shift_y_um},
        {"bit_depth", &bit_depth},
    };
    for (const auto& [name, ptr] : table)
      if (n == name) return ptr;
    return nullptr;
  }
  /// Reduced area in raster pixels: scan_w x scan_h from (scan_x, scan_y); a zero size runs to
  /// the frame edge.
  int area_w() const { return static_cast<int>(scan_w > 0 ? scan_w : width - scan_x); }
  int area_h() const { return static_cast<int>(scan_h > 0 ? scan_h : height - scan_y); }
  /// Frame size: the area sampled at every scan_step-th raster position (a last, partial cell
  /// counts as a sample).
  int step() const { return static_cast<int>(scan_step); }
  int out_w() const { return (area_w() + step() - 1) / step(); }
  int out_h() const { return (area_h() + step() - 1) / step(); }
  /// Raster pixel: the full-resolution grid of width x height over the field.
  double raster_um() const { return kPixelUmAtMag1 / magnification * 512.0 / width; }
  /// Frame pixel: one sample covers a scan_step x scan_step cell of the raster.
  double pixel_um() const { return raster_um() * scan_step; }
  /// Offset (raster pixels, from the field centre) of frame pixel (0, 0)'s centre: the centre of
  /// its cell.
  double origin_x_px() const { return scan_x + 0.5 * scan_step - 0.5 * width; }
  double origin_y_px() const { return scan_y + 0.5 * scan_step - 0.5 * height; }
};

// Filament emission after switch-on (thesis 3.3.4, figs. 3.17-3.18): a rise, a dip, then slow
// growth that is stable to 1 % after about 50 minutes.
double filament_factor(double t_s, bool tungsten) {
  if (!tungsten) return 1.0;
  if (t_s <= 0) return 0.0;
  const double m = t_s / 60.0;
  return (1 - std::exp(-m / 2.0)) * (1 - 0.25 * std::exp(-std::pow((m - 8.0) / 4.0, 2))) *
         (1 - 0.2 * std::exp(-m / 15.0));
}

struct Optics {
  double pixel_um = 0;   ///< frame pixel: raster pixel x scan step
  double render_um = 0;  ///< raster pixel: the grid the specimen and the probe are rendered on
  double wd_mm = 0, alpha = 0, d0_nm = 0, rotation_deg = 0, current_pa = 0;
  double dof_um = 0;
};

double probe_d0_nm(double kv, double current_pa, double alpha, double wd_mm, bool tungsten) {
  const double V = kv * 1e3;
  const double lambda_m = 1.226e-9 / std::sqrt(V * (1 + 0.978e-6 * V));
  // Reduced brightness ~ proportional to V: W hairpin 1e9, Schottky FEG 5e11 A/(m^2 sr) at 20 kV.
  const double beta = (tungsten ? 1e9 : 5e11) * kv / 20.0;
  const double I = current_pa * 1e-12;
  const double dg = std::sqrt(4 * I / (beta * M_PI * M_PI * alpha * alpha));
  const double cs = 1.0 * wd_mm * 1e-3, cc = 0.8 * wd_mm * 1e-3;  // lens aberrations ~ WD
  const double de = tungsten ? 2.5 : 0.7;
  const double ds = 0.5 * cs * alpha * alpha * alpha;
  const double dc = cc * (de / V) * alpha;
  const double dd = 1.22 * lambda_m / alpha;
  return 1e9 * std::sqrt(dg * dg + ds * ds + dc * dc + dd * dd);
}

// Gaussian blur with exact variance also for sub-pixel sigma; anisotropic probes through a 2-D
// kernel; large sigma through an area-downsampled copy.
cv::Mat gauss_kernel(double s) {
  if (s < 0.8) {
    const double w = 0.5 * s * s;
    return (cv::Mat_<float>(3, 1) << float(w), float(1 - 2 * w), float(w));
  }
  const int r = static_cast<int>(std::ceil(3.5 * s));
  cv::Mat k(2 * r + 1, 1, CV_32F);
  double sum = 0;
  for (int i = -r; i <= r; ++i)
    sum += (k.at<float>(i + r) = float(std::exp(-0.5 * i * i / (s * s))));
  k /= sum;
  return k;
}

void blur(cv::Mat& img, double sa, double sb, double psi) {
  const double smax = std::max(sa, sb);
  if (smax < 0.02) return;
  if (smax > 6) {
    const int f = std::max(2, static_cast<int>(smax / 3));
    cv::Mat small;
    cv::resize(img, small, cv::Size(std::max(1, img.cols / f), std::max(1, img.rows / f)), 0, 0,
               cv::INTER_AREA);
    auto adj = [f](double s) {
      return std::sqrt(std::max(s * s - (f * f - 1) / 12.0 - f * f / 6.0, 0.09)) / f;
    };
    blur(small, adj(sa), adj(sb), psi);
    cv::resize(small, img, img.size(), 0, 0, cv::INTER_LINEAR);
    return;
  }
  if (std::abs(sa - sb) < 0.03 * smax) {
    const cv::Mat k = gauss_kernel(0.5 * (sa + sb));
    cv::sepFilter2D(img, img, -1, k, k, cv::Point(-1, -1), 0, cv::BORDER_REFLECT_101);
    return;
  }
  const int r = static_cast<int>(std::ceil(3.5 * smax));
  cv::Mat k(2 * r + 1, 2 * r + 1, CV_32F);
  const double c = std::cos(psi), s = std::sin(psi);
  const double va = std::max(sa * sa, 0.04), vb = std::max(sb * sb, 0.04);
  double sum = 0;
  for (int y = -r; y <= r; ++y)
    for (int x = -r; x <= r; ++x) {
      const double a = c * x + s * y, b = -s * x + c * y;
      sum += (k.at<float>(y + r, x + r) = float(std::exp(-0.5 * (a * a / va + b * b / vb))));
    }
  k /= sum;
  cv::filter2D(img, img, -1, k, cv::Point(-1, -1), 0, cv::BORDER_REFLECT_101);
}

struct LineState {
  double spec_x_um = 0, spec_y_um = 0;  ///< chamber displacement of the specimen (stage + drift)
  double grip_x_um = 0, grip_y_um = 0;  ///< chamber displacement of the gripper (manip + drift)
};

}  // namespace

// =============================================================================================

struct World::Impl {
  Settings s;
  double focus_eff = 0;  // focus step after lens play
  std::uint64_t generation = 0, sequence = 0, frames = 0;
  std::shared_ptr<const Specimen> specimen;
  PiezoStage stage;
  std::array<double, 3> stage_cmd_v{};
  DriftModel drift;
  GripperGeometry gripper;
  double gripper_v = 0;
  std::array<double, 3> manip_um{};
  core::VirtualClock vclock;
  std::chrono::steady_clock::time_point rt_origin = std::chrono::steady_clock::now();
  std::atomic<std::int64_t> rt_offset_ns{0};
  /// System-clock time of the world's t = 0 in real-time mode, so frame headers carry wall time
  /// comparable across processes on one host (the physics runs on world time from 0).
  std::int64_t epoch_origin_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                                     std::chrono::system_clock::now().time_since_epoch())
                                     .count();
  double charge = 0;
  std::int64_t charge_t_ns = 0;
  /// The preset's operating point (512-px pixel size at its default magnification, kV): the
  /// pixel contrast share there is the reference the yields are calibrated at.
  double ref_pixel512_um = 0.02123, ref_kv = 15, ref_contrast_share = 1;
  double last_snr_db = 0;
  core::FramePtr last_frame;
  /// Wall time the last rendered frame took (virtual clock): what a repeat of it takes.
  std::chrono::steady_clock::duration last_render_wall{};
  std::mutex acquire_mu;

  Impl(const WorldConfig& c)
      : specimen(std::make_shared<Specimen>(specimen_from_name(c.specimen), c.seed, 15.0)),
        stage(c.stage),
        drift(DriftConfig::preset(c.drift), c.seed,
              specimen_from_name(c.specimen) == SpecimenKind::sio2_charging) {
    for (const Vibration& v : c.faults.vibrations) drift.add_vibration(v);
    for (int a = 0; a < 3; ++a) stage_cmd_v[a] = c.stage.initial_v;
  }
};

World::World(WorldConfig cfg)
    : cfg_(std::move(cfg)), curve_(cfg_.focus_curve_z0_mm > 0 ? cfg_.focus_curve_z0_mm : 10) {
  if (auto st = cfg_.validate()) throw std::invalid_argument(st.message());
  impl_ = std::make_unique<Impl>(cfg_);
  auto& s = impl_->s;
  const SpecimenKind kind = specimen_from_name(cfg_.specimen);
  switch (kind) {
    case SpecimenKind::gold_on_carbon:
      s.magnification = 10000;
      break;
    case SpecimenKind::chessboard:
      s.magnification = 1000;
      s.aperture_um = 50;
      s.beam_kv = 10;
      break;
    case SpecimenKind::microparts:
      s.magnification = 1000;
      break;
    case SpecimenKind::gripper_over_parts:
      s.magnification = 300;
      s.aperture_um = 70;
      break;
    case SpecimenKind::sio2_charging:
      s.magnification = 500;
      break;
  }
  s.bit_depth = cfg_.bit_depth;
  if (impl_->specimen->has_gripper()) impl_->gripper.height_mm = cfg_.gripper_height_mm;
  auto sp = std::make_shared<Specimen>(*impl_->specimen);
  // The preset's relative yields hold at its default voltage; other voltages follow the
  // universal SE yield curve of each material.
  sp->set_yield_reference_kv(s.beam_kv);
  sp->set_beam_kv(s.beam_kv);
  impl_->specimen = sp;
  impl_->ref_pixel512_um = kPixelUmAtMag1 / s.magnification;
  impl_->ref_kv = s.beam_kv;
  impl_->ref_contrast_share = pixel_contrast_share(
      impl_->ref_pixel512_um, sp->se2_spread_um(s.beam_kv), sp->se2_fraction());
  if (cfg_.magnification > 0) s.magnification = cfg_.magnification;
  // Start in focus on the substrate: the operator's first image.
  s.focus_pos = curve_.step_for_wd(cfg_.specimen_wd_mm);
  s.focus_step = std::round(s.focus_pos);
  impl_->focus_eff = s.focus_pos;
  // Gripper fingers straddle the field centre, fingers along +y.
  impl_->gripper.tip_x_um = 0;
  impl_->gripper.tip_y_um = -20;
  impl_->gripper.opening_um = 30;
}

World::~World() = default;

core::Result<std::shared_ptr<World>> World::create(WorldConfig cfg) {
  if (auto st = cfg.validate()) return st;
  try {
    return std::make_shared<World>(std::move(cfg));
  } catch (const std::exception& e) {
    return core::Error(core::Errc::invalid_argument, e.what());
  }
}

// ---------------------------------------------------------------------------------------------
// Parameters

core::Result<double> World::get_param(std::string_view name) const {
  std::lock_guard lk(mu_);
  if (name == "wd_mm") return curve_.wd_mm(impl_->s.focus_pos);
  const double* f = const_cast<Settings&>(impl_->s).field(name);
  if (!f)
    return core::Error(core::Errc::not_found, fmt::format("unknown SEM parameter '{}'", name));
  return *f;
}

core::Status World::set_param(std::string_view name, double value) {
  using core::Errc;
  if (name == "bit_depth") {
    if (value != 8 && value != 16)
      return {Errc::out_of_range, fmt::format("bit_depth: value {} is not one of 8, 16", value)};
  } else {
    const hw::ParamSpec* spec = hw::find_param_spec(name);
    if (!spec) return {Errc::not_found, fmt::format("unknown SEM parameter '{}'", name)};
    if (auto st = hw::validate_param(*spec, value)) return st;
  }
  std::lock_guard lk(mu_);
  Settings n = impl_->s;
  if (name == "wd_mm") {
    // Fine focus: the lens takes the exact value, the integer step reports the nearest one.
    n.focus_pos = curve_.step_for_wd(value);
    n.focus_step = std::round(n.focus_pos);
  } else {
    *n.field(name) = value;
    if (name == "focus_step") n.focus_pos = value;
  }
  // Cross-parameter limits: the reduced area must lie inside the frame.
  if (n.scan_w > 0 && n.scan_x + n.scan_w > n.width)
    return {Errc::out_of_range,
            fmt::format("{}: value {} puts the scan area (x {} + w {}) outside the frame width {}",
                        name, value, n.scan_x, n.scan_w, n.width)};
  if (n.scan_h > 0 && n.scan_y + n.scan_h > n.height)
    return {Errc::out_of_range,
            fmt::format("{}: value {} puts the scan area (y {} + h {}) outside the frame height {}",
                        name, value, n.scan_y, n.scan_h, n.height)};
  if (n.scan_w == 0 && n.scan_x > 0 && n.scan_x >= n.width)
    return {Errc::out_of_range, fmt::format("{}: value {}: scan_x {} is outside the frame width {}",
                                            name, value, n.scan_x, n.width)};
  if (n.scan_h == 0 && n.scan_y > 0 && n.scan_y >= n.height)
    return {Errc::out_of_range,
            fmt::format("{}: value {}: scan_y {} is outside the frame height {}", name, value,
                        n.scan_y, n.height)};
  if (n.focus_pos != impl_->s.focus_pos) {
    // Objective-lens hysteresis: a play operator on the lens setting (it lags on reversal).
    const double r = 0.5 * cfg_.lens_hysteresis_steps;
    impl_->focus_eff = std::max(n.focus_pos - r, std::min(n.focus_pos + r, impl_->focus_eff));
  }
  if (n.beam_kv != impl_->s.beam_kv) {
    auto sp = std::make_shared<Specimen>(*impl_->specimen);
    sp->set_beam_kv(n.beam_kv);
    impl_->specimen = sp;
  }
  impl_->s = n;
  ++impl_->generation;
  return {};
}

std::uint64_t World::settings_generation() const {
  std::lock_guard lk(mu_);
  return impl_->generation;
}

std::uint64_t World::next_sequence() const {
  std::lock_guard lk(mu_);
  return impl_->sequence;
}

// ---------------------------------------------------------------------------------------------
// Time

std::int64_t World::now_ns() const {
  if (!cfg_.real_time) return impl_->vclock.now_ns();
  const auto dt = std::chrono::steady_clock::now() - impl_->rt_origin;
  return std::chrono::duration_cast<std::chrono::nanoseconds>(dt).count() +
         impl_->rt_offset_ns.load();
}

void World::advance_time_s(double s) {
  if (!(s > 0)) return;
  std::lock_guard lk(mu_);
  const auto dt = static_cast<std::int64_t>(s * 1e9);
  if (cfg_.real_time)
    impl_->rt_offset_ns += dt;
  else
    impl_->vclock.advance_ns(dt);
}

// ---------------------------------------------------------------------------------------------
// Devices

namespace {
bool in_windows(const std::vector<FaultPlan::Window>& w, double t_s) {
  return std::any_of(w.begin(), w.end(),
                     [&](const auto& x) { return t_s >= x.start_s && t_s < x.end_s; });
}
}  // namespace

void World::set_stage_voltage_v(int axis, double v) {
  if (axis < 0 || axis > 2 || !std::isfinite(v)) return;
  v = std::clamp(v, cfg_.stage.u_min_v, cfg_.stage.u_max_v);
  std::lock_guard lk(mu_);
  const std::int64_t t = now_ns();
  impl_->stage_cmd_v[axis] = v;
  if (in_windows(cfg_.faults.stage_noop, t * 1e-9)) return;  // no-op actuator fault
  impl_->stage.command(axis, v, t);
}

double World::stage_voltage_v(int axis) const {
  if (axis < 0 || axis > 2) return 0;
  std::lock_guard lk(mu_);
  return impl_->stage_cmd_v[axis];
}

void World::move_manipulator_steps(int axis, long steps) {
  // MM3A-like stick-slip: assumed 50 nm per coarse step in x/y, 20 nm in z (lowers the tip).
  static constexpr double kStepUm[3] = {0.05, 0.05, 0.02};
  if (axis < 0 || axis > 2) return;
  std::lock_guard lk(mu_);
  impl_->manip_um[axis] += kStepUm[axis] * static_cast<double>(steps);
}

void World::set_gripper_voltage_v(double v) {
  if (!std::isfinite(v)) return;
  v = std::clamp(v, 0.0, 150.0);
  std::lock_guard lk(mu_);
  impl_->gripper_v = v;
  impl_->gripper.opening_um = 30.0 * (1.0 - (v / 150.0) * (v / 150.0));
}

double World::gripper_force_sensor_v() const {
  std::lock_guard lk(mu_);
  const auto& g = impl_->gripper;
  const double tip_h_um = g.height_mm * 1e3 - impl_->manip_um[2];
  // Contact only if the jaws are lowered to a part between them; 2 uN/um squeeze, 20 mV/uN.
  const std::int64_t t = now_ns();
  double dx, dy;
  impl_->drift.displacement_nm(t * 1e-9, dx, dy);
  const double c = std::cos(cfg_.stage_rotation_deg * kDeg),
               s = std::sin(cfg_.stage_rotation_deg * kDeg);
  const double sx = impl_->stage.displacement_um(0, t), sy = impl_->stage.displacement_um(1, t);
  const double px = g.tip_x_um + impl_->manip_um[0] - (c * sx - s * sy);
  const double py = g.tip_y_um + 10 + impl_->manip_um[1] - (s * sx + c * sy);
  const double h = impl_->specimen->height_um(px, py) + impl_->stage.displacement_um(2, t);
  double force_un = 0;
  if (h > 0.5 && tip_h_um <= h) {
    const double width = h > 10 ? 10.0 : 6.0;
    force_un = 2.0 * std::max(0.0, width - g.opening_um);
  }
  return 0.02 * force_un;
}

bool World::connection_should_drop() const {
  std::lock_guard lk(mu_);
  return cfg_.faults.drop_connection_after_frames &&
         impl_->frames >= *cfg_.faults.drop_connection_after_frames;
}

double World::fault_brightness_delta() const {
  std::lock_guard lk(mu_);
  const double t = now_ns() * 1e-9;
  double d = 0;
  for (const auto& r : cfg_.faults.ramps) {
    if (r.param != "brightness" || t < r.start_s) continue;
    d += r.duration_s > 0 ? r.delta * std::min(1.0, (t - r.start_s) / r.duration_s) : r.delta;
  }
  return d;
}

// ---------------------------------------------------------------------------------------------
// Rendering

namespace {

struct RenderJob {
  Settings s;
  Optics o;
  std::shared_ptr<const Specimen> spec;
  bool has_gripper = false;
  GripperGeometry grip;
  double specimen_wd_mm = 10, stage_z_um = 0, manip_z_um = 0;
  double charge = 0, eff = 0.5, det_noise = 0.02, dark_um = 10, gain_current = 1;
  bool shot_noise = true, insulating = false;
  double astig_x_um = 0, astig_y_um = 0;
  double brightness = 50, contrast = 50;
  std::uint64_t noise_seed = 1;
  std::int64_t t_start_ns = 0;
  double line_ns = 0;
  double contrast_k = 1;  ///< pixel contrast share relative to the preset's operating point
};

struct LayerBlur {
  double sa = 0, sb = 0, psi = 0, dark = 1;
};

// Probe blur for a surface at pole-piece distance d_mm: Gaussian in-focus probe (FWHM d0) in
// quadrature with the defocus disc 2*alpha*|dz| (disc of diameter b has sigma b/4); the
// residual astigmatism splits the focus into two line foci +-A/2 (Erasmus & Smith 1982).
LayerBlur layer_blur(const RenderJob& j, double d_mm) {
  const double dz_um = (d_mm - j.o.wd_mm) * 1e3;
  const double ax = j.astig_x_um - j.s.stigmator_x * 1.0, ay = j.astig_y_um - j.s.stigmator_y * 1.0;
  const double A = std::hypot(ax, ay);
  const double p = j.o.render_um;
  const double s0 = j.o.d0_nm * 1e-3 / 2.3548;
  auto sig = [&](double dz) {
    const double b = 2 * j.o.alpha * std::abs(dz);
    return std::sqrt(s0 * s0 + b * b / 16) / p;
  };
  LayerBlur lb;
  lb.sa = sig(dz_um + 0.5 * A);
  lb.sb = sig(dz_um - 0.5 * A);
  lb.psi = 0.5 * std::atan2(ay, ax);
  const double b = 2 * j.o.alpha * std::abs(dz_um);
  lb.dark = 1.0 / std::sqrt(1.0 + (b / j.dark_um) * (b / j.dark_um));
  return lb;
}

struct FrameStats {
  double sum_c = 0, sum_c2 = 0, sum_n = 0, sum_n2 = 0;
  std::size_t n = 0;
};

}  // namespace

void World::interrupt() { interrupted_ = true; }

core::Result<core::FramePtr> World::acquire() {
  if (interrupted_) return core::Error(core::Errc::cancelled, "sim: scan interrupted (shutdown)");
  std::lock_guard acq(impl_->acquire_mu);
  const auto wall_start = std::chrono::steady_clock::now();
  std::chrono::steady_clock::duration repeat_wall{};
  RenderJob job;
  std::int64_t t0 = 0, t_end = 0;
  double frame_ns = 0;
  std::uint64_t frame_index = 0;
  core::FramePtr frozen_frame;
  auto frame = std::make_shared<core::Frame>();
  {
    // Everything the frame is scanned with is taken here, in one critical section with its
    // sequence number and settings generation: a parameter set while the scan runs applies
    // from the next frame, whose number the image server reports as effective_from_sequence.
    std::lock_guard lk(mu_);
    auto& I = *impl_;
    job.s = I.s;
    const Settings& s = job.s;
    const int W = s.out_w(), H = s.out_h();
    job.line_ns = W * s.line_repeat * (s.dwell_ns + cfg_.pixel_dead_ns) + cfg_.line_dead_ns;
    // Thesis eq. 2.2 at n = M: t_M = N t_p M + (M - 1) t_ld, repeated frame_repeat times, with
    // N x M the samples of the (stepped) scan.
    frame_ns = s.frame_repeat *
               (static_cast<double>(H) * W * s.line_repeat * (s.dwell_ns + cfg_.pixel_dead_ns) +
                (H - 1) * cfg_.line_dead_ns);
    t0 = now_ns();
    t_end = t0 + static_cast<std::int64_t>(frame_ns);
    frame_index = I.frames;
    // Frozen-frame fault: the previous image again, with a new sequence number.
    const bool frozen =
        I.last_frame &&
        std::any_of(cfg_.faults.freezes.begin(), cfg_.faults.freezes.end(), [&](const auto& f) {
          return frame_index >= f.from_frame && frame_index < f.from_frame + f.count;
        });
    if (frozen) {
      auto f = std::make_shared<core::Frame>(*I.last_frame);
      f->header.sequence = I.sequence++;
      ++I.frames;
      if (!cfg_.real_time) I.vclock.set_ns(t_end);
      repeat_wall = I.last_render_wall;
      frozen_frame = f;
    } else {
      auto& h = frame->header;
      h.sequence = I.sequence++;
      h.settings_generation = I.generation;
      // Commanded stage position at scan start: the nominal linear voltage map (100 um over
      // -20..130 V).
      const double um_per_v = cfg_.stage.travel_um / (cfg_.stage.u_max_v - cfg_.stage.u_min_v);
      h.stage.x_um = (I.stage_cmd_v[0] - cfg_.stage.u_min_v) * um_per_v;
      h.stage.y_um = (I.stage_cmd_v[1] - cfg_.stage.u_min_v) * um_per_v;
      h.stage.z_um = (I.stage_cmd_v[2] - cfg_.stage.u_min_v) * um_per_v;

      job.o.pixel_um = s.pixel_um();
      job.o.render_um = s.raster_um();
      job.o.wd_mm = curve_.wd_mm(I.focus_eff);
      job.o.alpha = s.aperture_um * 1e-3 / (2 * job.o.wd_mm);
      const bool tungsten = cfg_.gun == "tungsten";
      const double g_fil = filament_factor(t0 * 1e-9 + cfg_.filament_on_s, tungsten);
      job.o.current_pa = s.probe_current_pa * g_fil;
      job.o.d0_nm = probe_d0_nm(s.beam_kv, s.probe_current_pa, job.o.alpha, job.o.wd_mm, tungsten);
      job.o.rotation_deg =
          s.scan_rotation_deg + cfg_.rotation_ref_deg * (std::sqrt(10.0 / job.o.wd_mm) - 1.0);
      job.gain_current = g_fil;
      job.spec = I.specimen;
      job.has_gripper = I.specimen->has_gripper();
      job.grip = I.gripper;
      job.manip_z_um = I.manip_um[2];
      job.specimen_wd_mm = cfg_.specimen_wd_mm;
      job.stage_z_um = I.stage.displacement_um(2, t0);
      job.insulating = I.specimen->insulating();
      job.charge = I.charge;
      job.eff = cfg_.collection_efficiency;
      job.det_noise = cfg_.detector_noise;
      job.shot_noise = cfg_.shot_noise;
      job.dark_um = cfg_.dark_defocus_um;
      h.stigmator_x = s.stigmator_x;  // the setting, before it becomes um below
      h.stigmator_y = s.stigmator_y;
      // Stigmator percent -> um of focal split corrected.
      job.astig_x_um = cfg_.astig_x_um;
      job.astig_y_um = cfg_.astig_y_um;
      job.s.stigmator_x *= cfg_.stigmator_um_per_pct;
      job.s.stigmator_y *= cfg_.stigmator_um_per_pct;
      double db = 0, dc = 0;
      for (const auto& r : cfg_.faults.ramps) {
        if (t0 * 1e-9 < r.start_s) continue;
        const double v = r.duration_s > 0
                             ? r.delta * std::min(1.0, (t0 * 1e-9 - r.start_s) / r.duration_s)
                             : r.delta;
        (r.param == "contrast" ? dc : db) += v;
      }
      job.brightness = s.brightness + db;
      job.contrast = s.contrast + dc;
      job.noise_seed = mix64(cfg_.seed, 0xF7A3Eull, frame_index);
      // Contrast share of the pixel's own spot vs the preset's operating point (thesis 3.3.3,
      // fig. 3.16): the 512-px pixel size of this field against the SE2 spread at this kV.
      const double p512 = kPixelUmAtMag1 / s.magnification;
      if (p512 != I.ref_pixel512_um || s.beam_kv != I.ref_kv)
        job.contrast_k = pixel_contrast_share(p512, I.specimen->se2_spread_um(s.beam_kv),
                                              I.specimen->se2_fraction()) /
                         I.ref_contrast_share;
      job.t_start_ns = t0;
    }
  }
  if (frozen_frame) {
    // A repeated frame takes as long as a scan: frame time on the real-time clock, and on the
    // virtual clock the wall time the repeated image took to render. Returned at once, a frozen
    // stream was a busy loop publishing tens of thousands of frames a second, which starved the
    // image server's network thread so that under load no frame reached a subscriber for
    // seconds.
    const auto pace_until = wall_start + repeat_wall;
    while (cfg_.real_time ? now_ns() < t_end : std::chrono::steady_clock::now() < pace_until) {
      if (interrupted_)
        return core::Error(core::Errc::cancelled, "sim: scan interrupted (shutdown)");
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    return frozen_frame;
  }

  const Settings& s = job.s;
  const int W = s.out_w(), H = s.out_h();
  const double p = job.o.pixel_um;
  const double th = job.o.rotation_deg * kDeg;
  const double ct = std::cos(th), st = std::sin(th);
  const double phi = cfg_.stage_rotation_deg * kDeg, cp = std::cos(phi), sp = std::sin(phi);
  // Scan step q: the beam, with the same probe, visits every q-th raster position, so each
  // sample is one probe footprint at the centre of its q x q cell (undersampling, not an
  // average over the cell). The specimen is therefore rendered and blurred on the raster grid
  // (pixel pr) and read at the cells' centres: render coordinates are raster pixels from the
  // centre of raster pixel (scan_x, scan_y), frame pixel (i, j) sits at (q i + c0, q j + c0),
  // and the chamber position of render point (x, y) is shift + pr R(th) (rx0 + x, ry0 + y).
  const int q = s.step();
  const double c0 = 0.5 * (q - 1);
  const double pr = job.o.render_um;
  const double exx = pr * ct, exy = pr * st, eyx = -pr * st, eyy = pr * ct;
  const double rx0 = s.scan_x + 0.5 - 0.5 * s.width, ry0 = s.scan_y + 0.5 - 0.5 * s.height;
  const double ox = s.beam_shift_x_um + pr * (ct * rx0 - st * ry0);
  const double oy = s.beam_shift_y_um + pr * (st * rx0 + ct * ry0);

  auto line_state = [&](std::int64_t t) {
    LineState ls;
    double dx, dy;
    impl_->drift.displacement_nm(t * 1e-9, dx, dy);
    const double sx = impl_->stage.displacement_um(0, t), sy = impl_->stage.displacement_um(1, t);
    ls.spec_x_um = cp * sx - sp * sy + dx * 1e-3;
    ls.spec_y_um = sp * sx + cp * sy + dy * 1e-3;
    ls.grip_x_um = impl_->manip_um[0] + dx * 1e-3;
    ls.grip_y_um = impl_->manip_um[1] + dy * 1e-3;
    return ls;
  };

  // Blur per specimen layer and for the gripper.
  const auto& heights = job.spec->layer_heights_um();
  std::vector<LayerBlur> lb;
  for (double h : heights)
    lb.push_back(layer_blur(job, job.specimen_wd_mm - (h + job.stage_z_um) * 1e-3));
  LayerBlur gb;
  if (job.has_gripper)
    gb = layer_blur(job, job.specimen_wd_mm - job.grip.height_mm + job.manip_z_um * 1e-3);
  const double cap = q * std::max(W, H) / 4.0 + 1;  // raster pixels
  double smin = 1e300, smax = 0;
  auto upd = [&](LayerBlur& b) {
    b.sa = std::min(b.sa, cap), b.sb = std::min(b.sb, cap);
    smin = std::min(smin, std::min(b.sa, b.sb));
    smax = std::max(smax, std::max(b.sa, b.sb));
  };
  for (auto& b : lb) upd(b);
  if (job.has_gripper) upd(gb);
  const int k = std::clamp(static_cast<int>(smin / 3.0), 1, 32);
  // Margin for motion within one raster segment. On the virtual clock every line's displacement
  // is known up front, so a still scene needs none; in real time allow 8 raster px, then
  // re-raster.
  auto to_px = [&](double dxu, double dyu, double& ix, double& iy) {
    ix = (dxu * ct + dyu * st) / pr;
    iy = (-dxu * st + dyu * ct) / pr;
  };
  // Averaging passes: frame_repeat scans the whole frame r_f times (a pass every T / r_f), and
  // line_repeat scans each line r_l times in a row (a pass every W (t_D + t_d)); each pass is
  // rendered at its own time with 1 / (r_l r_f) of the dose, so drift accrues over the passes.
  const int n_fp = static_cast<int>(s.frame_repeat), n_lp = static_cast<int>(s.line_repeat);
  const int n_pass = n_fp * n_lp;
  const double pass_frame_ns = frame_ns / n_fp;
  const double pass_line_ns = W * (s.dwell_ns + cfg_.pixel_dead_ns);
  auto pass_time = [&](int fp, int j, int lp) {
    return job.t_start_ns +
           static_cast<std::int64_t>(fp * pass_frame_ns + j * job.line_ns + lp * pass_line_ns);
  };
  // all_ls[(fp * H + j) * n_lp + lp]: the line state of every pass of every line.
  std::vector<LineState> all_ls;
  double motion_px = 8;
  if (!cfg_.real_time) {
    std::lock_guard lk(mu_);
    all_ls.reserve(static_cast<std::size_t>(H) * static_cast<std::size_t>(n_pass));
    for (int fp = 0; fp < n_fp; ++fp)
      for (int j = 0; j < H; ++j)
        for (int lp = 0; lp < n_lp; ++lp) all_ls.push_back(line_state(pass_time(fp, j, lp)));
    double dev = 0;
    for (const LineState& L : all_ls) {
      double a, b, c, d;
      to_px(L.spec_x_um - all_ls[0].spec_x_um, L.spec_y_um - all_ls[0].spec_y_um, a, b);
      to_px(L.grip_x_um - all_ls[0].grip_x_um, L.grip_y_um - all_ls[0].grip_y_um, c, d);
      dev = std::max({dev, std::abs(a), std::abs(b), std::abs(c), std::abs(d)});
    }
    motion_px = std::min(8.0, std::ceil(dev) + 1.0);
  }
  const double kMotionPx = motion_px;
  const int m = static_cast<int>(std::ceil(3.5 * smax + kMotionPx + 2 * k + 2));

  const int bits = static_cast<int>(s.bit_depth);
  frame->image.create(H, W, bits == 16 ? CV_16UC1 : CV_8UC1);

  // Electrons and detector noise of one pass; the passes are averaged.
  const double n_ref = job.eff * s.probe_current_pa * 1e-12 * s.dwell_ns * 1e-9 / kElectronC;
  const double det_sigma = job.det_noise * std::sqrt(1000.0 / s.dwell_ns);
  const double gain = 0.8 * std::pow(10.0, (job.contrast - 50) / 50.0);
  const double offset = 0.5 + (job.brightness - 50) / 100.0;
  const double full = bits == 16 ? 65535.0 : 255.0;
  const FastNormal& fast_normal = FastNormal::instance();
  const SmallPoisson& small_poisson = SmallPoisson::instance();
  FrameStats stats;

  // Segment state: a blurred raster valid for lines near its reference displacement.
  thread_local cv::Mat S_spec, S_grip;
  LineState ref{};
  int seg_j0 = 0, seg_j1 = -1;
  std::vector<float> clean(W), line_sig(W);
  std::vector<LineState> chunk_ls;

  auto build_segment = [&](int ja, int jb, const LineState& r) {
    seg_j0 = ja, seg_j1 = jb, ref = r;
    // Grid point (u, v) <-> render coords (-m + u*k + (k-1)/2, q*ja - m + v*k + (k-1)/2).
    const double fi0 = -m + (k - 1) / 2.0, fj0 = q * ja - m + (k - 1) / 2.0;
    RasterGrid g;
    g.cols = static_cast<int>(std::ceil((q * W + 2.0 * m) / k)) + 2;
    g.rows = static_cast<int>(std::ceil((q * (jb - ja) + 2.0 * m) / k)) + 2;
    g.dux_um = exx * k, g.duy_um = exy * k, g.dvx_um = eyx * k, g.dvy_um = eyy * k;
    const double cx = ox + exx * fi0 + eyx * fj0, cy = oy + exy * fi0 + eyy * fj0;
    thread_local cv::Mat gcov, gyield;
    if (job.has_gripper) {
      RasterGrid gg = g;
      gg.x0_um = cx - r.grip_x_um, gg.y0_um = cy - r.grip_y_um;
      rasterize_gripper(job.grip, job.spec->texture(), gg, gcov, gyield,
                        job.spec->yield_factor(Material::silicon));
    }
    g.x0_um = cx - r.spec_x_um, g.y0_um = cy - r.spec_y_um;
    thread_local std::vector<cv::Mat> layers;
    job.spec->rasterize(g, layers, job.has_gripper ? &gcov : nullptr, job.charge);
    S_spec.create(g.rows, g.cols, CV_32F);
    S_spec.setTo(0);
    // A raster k times coarser already blurs by its area sampling (k^2/12) and the bilinear
    // read-back (~k^2/6): remove that from the probe variance.
    auto rs = [&](double sg) {
      return k > 1 ? std::sqrt(std::max(sg * sg - k * k / 4.0, 0.0)) / k : sg;
    };
    for (std::size_t l = 0; l < layers.size(); ++l) {
      blur(layers[l], rs(lb[l].sa), rs(lb[l].sb), lb[l].psi - th);
      cv::scaleAdd(layers[l], lb[l].dark, S_spec, S_spec);
    }
    if (job.contrast_k != 1.0) {
      // Contrast about the segment's mean signal (the SE2 background keeps the mean).
      const double mu = cv::mean(S_spec)[0];
      S_spec.convertTo(S_spec, CV_32F, job.contrast_k, mu * (1 - job.contrast_k));
    }
    if (job.has_gripper) {
      blur(gyield, rs(gb.sa), rs(gb.sb), gb.psi - th);
      S_grip = gyield * gb.dark;
    }
  };

  auto sample_row = [&](const cv::Mat& S, double dxp, double dyp, int j, int ja, float* out,
                        bool add) {
    // Frame pixel (i, j), displaced by (dx, dy) raster px: render (q i + c0 + dx, q j + c0 + dy)
    // -> grid (u, v).
    const double v = (q * (j - ja) + c0 + dyp + m - (k - 1) / 2.0) / k;
    const int v0 = std::clamp(static_cast<int>(std::floor(v)), 0, S.rows - 2);
    const auto fv = static_cast<float>(std::clamp(v - v0, 0.0, 1.0));
    const float* r0 = S.ptr<float>(v0);
    const float* r1 = S.ptr<float>(v0 + 1);
    const double u0 = (c0 + dxp + m - (k - 1) / 2.0) / k, du = static_cast<double>(q) / k;
    for (int i = 0; i < W; ++i) {
      const double u = u0 + i * du;
      const int ui = std::clamp(static_cast<int>(u), 0, S.cols - 2);
      const auto fu = static_cast<float>(u - ui);
      const float a = r0[ui] + fu * (r0[ui + 1] - r0[ui]);
      const float b = r1[ui] + fu * (r1[ui + 1] - r1[ui]);
      const float val = a + fv * (b - a);
      out[i] = add ? out[i] + val : val;
    }
  };

  constexpr int kChunk = 32;
  // Sums over the frame passes (frame_repeat > 1): the mean signal and the mean measurement.
  cv::Mat acc_sig, acc_meas;
  if (n_fp > 1) {
    acc_sig = cv::Mat::zeros(H, W, CV_32F);
    acc_meas = cv::Mat::zeros(H, W, CV_32F);
  }
  std::vector<float> line_s(W), line_m(W);
  const float inv_pass = 1.0f / static_cast<float>(n_pass);
  const auto fn_ref = static_cast<float>(n_ref);
  const float inv_ref = n_ref > 0 ? 1.0f / fn_ref : 0.0f;
  const auto fgain = static_cast<float>(gain), foff = static_cast<float>(offset - 0.5 * gain);
  const auto fdet = static_cast<float>(det_sigma), ffull = static_cast<float>(full);
  const bool shot = job.shot_noise && n_ref > 0;
  for (int fp = 0; fp < n_fp; ++fp) {
    for (int jc = 0; jc < H; jc += kChunk) {
      const int je = std::min(H, jc + kChunk);
      const auto t_chunk = pass_time(fp, jc, 0);
      if (cfg_.real_time) {
        // Lines are "scanned" as wall time passes, so devices moving meanwhile show in the frame.
        while (now_ns() < t_chunk) {
          if (interrupted_)
            return core::Error(core::Errc::cancelled, "sim: scan interrupted (shutdown)");
          std::this_thread::sleep_for(std::chrono::microseconds(200));
        }
      }
      chunk_ls.clear();
      if (cfg_.real_time) {
        std::lock_guard lk(mu_);
        for (int j = jc; j < je; ++j)
          for (int lp = 0; lp < n_lp; ++lp) chunk_ls.push_back(line_state(pass_time(fp, j, lp)));
      } else {
        const auto a = static_cast<std::ptrdiff_t>((static_cast<std::size_t>(fp) * H + jc) * n_lp);
        const auto b = static_cast<std::ptrdiff_t>((static_cast<std::size_t>(fp) * H + je) * n_lp);
        chunk_ls.assign(all_ls.begin() + a, all_ls.begin() + b);
      }
      for (int j = jc; j < je; ++j) {
        for (int lp = 0; lp < n_lp; ++lp) {
          const LineState& L = chunk_ls[static_cast<std::size_t>((j - jc) * n_lp + lp)];
          double sdx, sdy, gdx = 0, gdy = 0;
          to_px(ref.spec_x_um - L.spec_x_um, ref.spec_y_um - L.spec_y_um, sdx, sdy);
          if (job.has_gripper)
            to_px(ref.grip_x_um - L.grip_x_um, ref.grip_y_um - L.grip_y_um, gdx, gdy);
          const bool fits = j >= seg_j0 && j < seg_j1 && std::abs(sdx) < kMotionPx &&
                            std::abs(sdy) < kMotionPx && std::abs(gdx) < kMotionPx &&
                            std::abs(gdy) < kMotionPx;
          if (!fits) {
            build_segment(j, std::min(H, j + std::max(1, 512 / q)), L);  // <= 512 raster rows
            sdx = sdy = gdx = gdy = 0;
          }
          sample_row(S_spec, sdx, sdy, j, seg_j0, clean.data(), false);
          if (job.has_gripper) sample_row(S_grip, gdx, gdy, j, seg_j0, clean.data(), true);

          // One pass of the line: shot noise of its electrons plus detector noise.
          const auto pass_id = static_cast<std::uint64_t>(fp * n_lp + lp);
          Rng rng(pass_id == 0 ? mix64(job.noise_seed, static_cast<std::uint64_t>(j))
                               : mix64(job.noise_seed, static_cast<std::uint64_t>(j), pass_id));
          double line_gain = job.gain_current;
          if (job.insulating && job.charge > 0) line_gain *= 1.0 + 0.05 * job.charge * rng.normal();
          const auto lgain = static_cast<float>(line_gain);
          for (int i = 0; i < W; ++i) {
            const float sig = std::max(0.0f, clean[i] * lgain);
            float meas = sig;
            const std::uint64_t rbits = rng.next();
            if (shot) {
              const float lam = sig * fn_ref;
              // Normal approximation above 12 electrons (skewness < 0.29), exact inversion below.
              const float cnt =
                  lam >= 12.0f
                      ? std::max(0.0f, lam + std::sqrt(lam) *
                                                 fast_normal(static_cast<std::uint32_t>(rbits)))
                      : static_cast<float>(small_poisson(lam, rng.next()));
              meas = cnt * inv_ref;
            }
            meas += fdet * fast_normal(static_cast<std::uint32_t>(rbits >> 32));
            if (lp == 0) {
              line_s[i] = sig, line_m[i] = meas;
            } else {
              line_s[i] += sig, line_m[i] += meas;
            }
          }
        }
        if (n_fp > 1) {
          float* as = acc_sig.ptr<float>(j);
          float* am = acc_meas.ptr<float>(j);
          for (int i = 0; i < W; ++i) as[i] += line_s[i], am[i] += line_m[i];
          if (fp < n_fp - 1) continue;
          std::copy(as, as + W, line_s.begin());
          std::copy(am, am + W, line_m.begin());
        }
        // The average of the passes: detector output, clipping and quantisation. The truth's
        // SNR is that of the image delivered: the noise-free pixel (clipped and quantised the
        // same way) against the delivered pixel minus it. Taken before clipping, it overstated
        // the image SNR by about 1 dB at the default brightness/contrast, where 4-22 % of a
        // gold-on-carbon frame saturates and the clipped pixels carry no noise.
        void* rowp = frame->image.ptr(j);
        double sc = 0, sc2 = 0, sn = 0, sn2 = 0;
        for (int i = 0; i < W; ++i) {
          const float sig = line_s[i] * inv_pass, meas = line_m[i] * inv_pass;
          const float vc = foff + fgain * sig;
          const float dn = fgain * (meas - sig);
          const auto q = static_cast<int>(std::min(std::max(vc + dn, 0.0f), 1.0f) * ffull + 0.5f);
          const auto qc = static_cast<int>(std::min(std::max(vc, 0.0f), 1.0f) * ffull + 0.5f);
          const double d = q - qc;
          sc += qc, sc2 += double(qc) * qc, sn += d, sn2 += d * d;
          if (bits == 16)
            static_cast<std::uint16_t*>(rowp)[i] = static_cast<std::uint16_t>(q);
          else
            static_cast<std::uint8_t*>(rowp)[i] = static_cast<std::uint8_t>(q);
        }
        stats.sum_c += sc, stats.sum_c2 += sc2, stats.sum_n += sn, stats.sum_n2 += sn2;
        stats.n += static_cast<std::size_t>(W);
      }
    }
  }

  double snr_db = 0;
  if (stats.n > 0) {
    const double mean = stats.sum_c / stats.n;
    const double var_c = std::max(stats.sum_c2 / stats.n - mean * mean, 0.0);
    const double mean_n = stats.sum_n / stats.n;
    const double var_n = std::max(stats.sum_n2 / stats.n - mean_n * mean_n, 0.0);
    snr_db = var_n > 0 ? 10 * std::log10(std::max(var_c, 1e-30) / var_n) : 300.0;
  }

  auto& h = frame->header;
  const std::int64_t header_origin = cfg_.real_time ? impl_->epoch_origin_ns : 0;
  h.scan_start_ns = t0 + header_origin;
  h.scan_end_ns = t_end + header_origin;
  h.width = W;
  h.height = H;
  h.bit_depth = bits;
  h.pixel_size_nm = p * 1e3;
  h.dwell_ns = s.dwell_ns;
  h.magnification = s.magnification;
  h.wd_mm = curve_.wd_mm(s.focus_pos);
  h.focus_step = static_cast<int>(s.focus_step);
  h.scan_rotation_deg = s.scan_rotation_deg;
  h.line_repeat = static_cast<int>(s.line_repeat);
  h.frame_repeat = static_cast<int>(s.frame_repeat);
  h.beam_kv = s.beam_kv;
  h.probe_current_pa = s.probe_current_pa;
  h.brightness = s.brightness;
  h.contrast = s.contrast;
  h.aperture_um = s.aperture_um;
  h.raster_width = static_cast<int>(s.width);
  h.raster_height = static_cast<int>(s.height);
  h.scan_x = static_cast<int>(s.scan_x);
  h.scan_y = static_cast<int>(s.scan_y);
  h.scan_w = static_cast<int>(s.scan_w);
  h.scan_h = static_cast<int>(s.scan_h);
  h.scan_step = static_cast<int>(s.scan_step);
  h.beam_shift_x_um = s.beam_shift_x_um;
  h.beam_shift_y_um = s.beam_shift_y_um;
  {
    std::lock_guard lk(mu_);
    auto& I = *impl_;
    ++I.frames;
    I.last_snr_db = snr_db;
    if (job.insulating) {
      // Charge builds with dose (faster at high magnification: dose per area) and leaks away.
      const double dt_idle = std::max(0.0, (t0 - I.charge_t_ns) * 1e-9);
      I.charge *= std::exp(-dt_idle / (10 * cfg_.charging_tau_s));
      const double rate =
          (s.probe_current_pa / 20.0) * (s.magnification / 500.0) * (s.magnification / 500.0);
      I.charge = 1 - (1 - I.charge) *
                         std::exp(-frame_ns * 1e-9 * std::min(rate, 100.0) / cfg_.charging_tau_s);
      I.charge_t_ns = t_end;
    }
    I.last_frame = frame;
    I.last_render_wall = std::chrono::steady_clock::now() - wall_start;
    if (!cfg_.real_time && I.vclock.now_ns() < t_end) I.vclock.set_ns(t_end);
  }
  if (cfg_.real_time)
    while (now_ns() < t_end) {
      if (interrupted_)
        return core::Error(core::Errc::cancelled, "sim: scan interrupted (shutdown)");
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
  return core::FramePtr(frame);
}

// ---------------------------------------------------------------------------------------------
// Truth

namespace {
/// Specimen drift (nm) as image motion (px, scan axes) for an image rotated by rotation_deg.
std::array<double, 2> drift_nm_to_px(double dx_nm, double dy_nm, double rotation_deg,
                                     double pixel_um) {
  const double th = rotation_deg * kDeg;
  return {(dx_nm * std::cos(th) + dy_nm * std::sin(th)) * 1e-3 / pixel_um,
          (-dx_nm * std::sin(th) + dy_nm * std::cos(th)) * 1e-3 / pixel_um};
}
}  // namespace

std::array<double, 3> World::true_stage_um() const {
  std::lock_guard lk(mu_);
  const std::int64_t t = now_ns();
  return {impl_->stage.displacement_um(0, t), impl_->stage.displacement_um(1, t),
          impl_->stage.displacement_um(2, t)};
}

Truth World::truth() const {
  std::lock_guard lk(mu_);
  const auto& I = *impl_;
  const Settings& s = I.s;
  Truth t;
  const std::int64_t now = now_ns();
  t.time_s = now * 1e-9;
  t.frames = I.frames;
  t.pixel_size_nm = s.pixel_um() * 1e3;
  for (int a = 0; a < 3; ++a) {
    t.stage_um[a] = I.stage.displacement_um(a, now);
    t.stage_voltage_v[a] = I.stage_cmd_v[a];
  }
  double dx, dy;
  I.drift.displacement_nm(t.time_s, dx, dy);
  t.drift_nm = {dx, dy};
  t.focal_plane_wd_mm = curve_.wd_mm(I.focus_eff);
  t.image_rotation_deg =
      s.scan_rotation_deg + cfg_.rotation_ref_deg * (std::sqrt(10.0 / t.focal_plane_wd_mm) - 1.0);
  t.drift_px = drift_nm_to_px(dx, dy, t.image_rotation_deg, s.pixel_um());
  t.stage_rotation_deg = cfg_.stage_rotation_deg;
  // Field centre in specimen coordinates.
  const double phi = cfg_.stage_rotation_deg * kDeg;
  const double cx = s.beam_shift_x_um -
                    (std::cos(phi) * t.stage_um[0] - std::sin(phi) * t.stage_um[1]) - dx * 1e-3;
  const double cy = s.beam_shift_y_um -
                    (std::sin(phi) * t.stage_um[0] + std::cos(phi) * t.stage_um[1]) - dy * 1e-3;
  double h = I.specimen->height_um(cx, cy);
  double wd = cfg_.specimen_wd_mm - (h + t.stage_um[2]) * 1e-3;
  if (I.specimen->has_gripper()) {
    const auto& g = I.gripper;
    const double gx = s.beam_shift_x_um - I.manip_um[0] - dx * 1e-3 - g.tip_x_um;
    const double gy = s.beam_shift_y_um - I.manip_um[1] - dy * 1e-3 - g.tip_y_um;
    const bool on_finger = gy >= 0 && gy <= g.finger_length_um &&
                           std::abs(gx) >= 0.5 * g.opening_um &&
                           std::abs(gx) <= 0.5 * g.opening_um + g.finger_width_um;
    if (on_finger) {
      h = g.height_mm * 1e3 - I.manip_um[2];
      wd = cfg_.specimen_wd_mm - h * 1e-3;
    }
  }
  t.height_um = h;
  t.wd_mm = wd;
  t.best_focus_step = curve_.step_for_wd(wd);
  const bool tungsten = cfg_.gun == "tungsten";
  t.beam_current_pa = s.probe_current_pa * filament_factor(t.time_s + cfg_.filament_on_s, tungsten);
  const double alpha = s.aperture_um * 1e-3 / (2 * t.focal_plane_wd_mm);
  t.semi_angle_mrad = alpha * 1e3;
  t.probe_diameter_nm =
      probe_d0_nm(s.beam_kv, s.probe_current_pa, alpha, t.focal_plane_wd_mm, tungsten);
  t.depth_of_focus_um = s.pixel_um() / alpha;  // eq. 4.2 with delta_sample = pixel size
  t.snr_db = I.last_snr_db;
  t.gripper_um = {I.gripper.tip_x_um + I.manip_um[0], I.gripper.tip_y_um + I.manip_um[1],
                  I.gripper.height_mm * 1e3 - I.manip_um[2]};
  t.gripper_opening_um = I.gripper.opening_um;
  return t;
}

DriftTruth World::drift_at(double frame_time_s) const {
  std::lock_guard lk(mu_);
  const auto& I = *impl_;
  const Settings& s = I.s;
  // Frame headers carry the simulated clock, offset by the wall-clock epoch in real-time mode.
  const double origin_s = cfg_.real_time ? static_cast<double>(I.epoch_origin_ns) * 1e-9 : 0.0;
  DriftTruth d;
  d.time_s = frame_time_s;
  double dx, dy;
  I.drift.displacement_nm(frame_time_s - origin_s, dx, dy);
  d.drift_nm = {dx, dy};
  const double rotation_deg =
      s.scan_rotation_deg +
      cfg_.rotation_ref_deg * (std::sqrt(10.0 / curve_.wd_mm(I.focus_eff)) - 1.0);
  d.drift_px = drift_nm_to_px(dx, dy, rotation_deg, s.pixel_um());
  return d;
}

std::string World::truth_json(const std::vector<double>& drift_at_s) const {
  const Truth t = truth();
  nlohmann::json j;
  j["time_s"] = t.time_s;
  j["best_focus_step"] = t.best_focus_step;
  j["wd_mm"] = t.wd_mm;
  j["focal_plane_wd_mm"] = t.focal_plane_wd_mm;
  j["height_um"] = t.height_um;
  j["stage_um"] = t.stage_um;
  j["stage_voltage_v"] = t.stage_voltage_v;
  j["drift_px"] = t.drift_px;
  j["drift_nm"] = t.drift_nm;
  j["pixel_size_nm"] = t.pixel_size_nm;
  j["snr_db"] = t.snr_db;
  j["image_rotation_deg"] = t.image_rotation_deg;
  j["stage_rotation_deg"] = t.stage_rotation_deg;
  j["probe_diameter_nm"] = t.probe_diameter_nm;
  j["beam_current_pa"] = t.beam_current_pa;
  j["depth_of_focus_um"] = t.depth_of_focus_um;
  j["semi_angle_mrad"] = t.semi_angle_mrad;
  j["gripper_um"] = t.gripper_um;
  j["gripper_opening_um"] = t.gripper_opening_um;
  j["frames"] = t.frames;
  j["specimen_wd_mm"] = cfg_.specimen_wd_mm;
  j["specimen"] = cfg_.specimen;
  j["seed"] = cfg_.seed;
  if (!drift_at_s.empty()) {
    nlohmann::json at = nlohmann::json::array();
    for (double ts : drift_at_s) {
      const DriftTruth d = drift_at(ts);
      at.push_back({{"time_s", d.time_s}, {"drift_nm", d.drift_nm}, {"drift_px", d.drift_px}});
    }
    j["drift_at"] = std::move(at);
  }
  return j.dump();
}

cv::Mat World::true_height_map_um() const {
  std::lock_guard lk(mu_);
  const auto& I = *impl_;
  const Settings& s = I.s;
  const int W = s.out_w(), H = s.out_h();
  const std::int64_t now = now_ns();
  double dx, dy;
  I.drift.displacement_nm(now * 1e-9, dx, dy);
  const double pr = s.raster_um(), k = s.scan_step;
  const double th = (s.scan_rotation_deg +
                     cfg_.rotation_ref_deg * (std::sqrt(10.0 / curve_.wd_mm(I.focus_eff)) - 1.0)) *
                    kDeg;
  const double phi = cfg_.stage_rotation_deg * kDeg;
  const double sx = I.stage.displacement_um(0, now), sy = I.stage.displacement_um(1, now),
               sz = I.stage.displacement_um(2, now);
  const double Dx = std::cos(phi) * sx - std::sin(phi) * sy + dx * 1e-3;
  const double Dy = std::sin(phi) * sx + std::cos(phi) * sy + dy * 1e-3;
  cv::Mat out(H, W, CV_32F);
  const auto& g = I.gripper;
  for (int j = 0; j < H; ++j)
    for (int i = 0; i < W; ++i) {
      const double a = (s.origin_x_px() + k * i) * pr, b = (s.origin_y_px() + k * j) * pr;
      const double cx = s.beam_shift_x_um + a * std::cos(th) - b * std::sin(th);
      const double cy = s.beam_shift_y_um + a * std::sin(th) + b * std::cos(th);
      double h = I.specimen->height_um(cx - Dx, cy - Dy) + sz;
      if (I.specimen->has_gripper()) {
        const double gx = cx - I.manip_um[0] - dx * 1e-3 - g.tip_x_um,
                     gy = cy - I.manip_um[1] - dy * 1e-3 - g.tip_y_um;
        const double w = g.finger_width_um * std::min(1.0, 0.5 + gy / 200.0);
        if (gy >= 0 && gy <= g.finger_length_um && std::abs(gx) >= 0.5 * g.opening_um &&
            std::abs(gx) <= 0.5 * g.opening_um + w)
          h = g.height_mm * 1e3 - I.manip_um[2];
      }
      out.at<float>(j, i) = static_cast<float>(h);
    }
  return out;
}

double World::best_focus_step_for_region(const cv::Rect& roi) const {
  const cv::Mat hm = true_height_map_um();
  const cv::Rect r = roi & cv::Rect(0, 0, hm.cols, hm.rows);
  if (r.area() == 0) return truth().best_focus_step;
  const double h = cv::mean(hm(r))[0];
  return curve_.step_for_wd(cfg_.specimen_wd_mm - h * 1e-3);
}

}  // namespace semservo::sim
