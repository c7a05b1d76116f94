#include "semservo/sim/world.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <thread>
#include <utility>

#include "artefacts.hpp"
#include "astigmatism.hpp"
#include "detector.hpp"
#include "raster_segment.hpp"
#include "render_job.hpp"
#include "scan_timeline.hpp"
#include "semservo/core/clock.hpp"
#include "semservo/hw/scan_controller.hpp"
#include "semservo/sim/handling_model.hpp"
#include "semservo/sim/random.hpp"

namespace semservo::sim {
namespace {

// Filament emission after switch-on (thesis 3.3.4, figs. 3.17-3.18): a rise, a dip, then slow
// growth that is stable to 1 % after about 50 minutes.
double filament_factor(double t_s, bool tungsten) {
  if (!tungsten) return 1.0;
  if (t_s <= 0) return 0.0;
  const double m = t_s / 60.0;
  return (1 - std::exp(-m / 2.0)) * (1 - 0.25 * std::exp(-std::pow((m - 8.0) / 4.0, 2))) *
         (1 - 0.2 * std::exp(-m / 15.0));
}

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

// A preset's operating point: magnification, objective aperture (um) and beam voltage (kV).
struct OperatingPoint {
  double magnification, aperture_um, beam_kv;
};

OperatingPoint operating_point(SpecimenKind kind) {
  switch (kind) {
    case SpecimenKind::gold_on_carbon:
      return {10000, 50, 15};
    case SpecimenKind::chessboard:
      return {1000, 50, 10};
    case SpecimenKind::microparts:
      return {1000, 50, 15};
    case SpecimenKind::gripper_over_parts:
      return {300, 70, 15};
    case SpecimenKind::sio2_charging:
      return {500, 50, 15};
    case SpecimenKind::handling:
      // 0.425 um pixels at 512 px: a 6 um part is 14 px, the 30 um gap 71 px, the field 217 um.
      return {500, 50, 15};
  }
  return {10000, 50, 15};
}

}  // namespace

// =============================================================================================

struct World::Impl {
  SemSettings s;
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
  Truth::Noise last_noise;
  std::array<double, 2> last_residual_astig_um{};  ///< of the last frame rendered
  core::FramePtr last_frame;
  /// Wall time the last rendered frame took (virtual clock): what a repeat of it takes.
  std::chrono::steady_clock::duration last_render_wall{};
  std::mutex acquire_mu;
  /// The renderer of the frame being scanned and its scratch rasters (under acquire_mu).
  RasterSegments segments;
  /// The "handling" preset's parts and contacts, and the force sensor's noise.
  std::unique_ptr<HandlingModel> handling;
  mutable Rng sensor_rng;

  Impl(const WorldConfig& c)
      : specimen(std::make_shared<Specimen>(specimen_from_name(c.specimen), c.seed, 15.0,
                                            c.handling.part_thickness_um)),
        stage(c.stage),
        drift(DriftConfig::preset(c.drift), c.seed,
              specimen_from_name(c.specimen) == SpecimenKind::sio2_charging) {
    for (const Vibration& v : c.faults.vibrations) drift.add_vibration(v);
    for (int a = 0; a < 3; ++a) stage_cmd_v[a] = c.stage.initial_v;
  }

  // Scan support, called with the world lock held.
  /// True when the fault plan freezes the next frame (and there is a frame to repeat).
  bool freeze_due(const FaultPlan& faults) const;
  /// The last frame again with the next sequence number; the virtual clock moves to t_end.
  core::FramePtr repeat_last_frame(bool real_time, std::int64_t t_end);
  /// The job a frame starting at t0 is scanned with; fills the header fields known at start.
  RenderJob snapshot(const WorldConfig& cfg, const core::FocusCurve& curve, std::int64_t t0,
                     core::FrameHeader& h);
  /// Specimen and gripper displacement at time t; (cp, sp): cos, sin of the stage rotation.
  LineState line_state(std::int64_t t, double cp, double sp) const;
  /// Insulator charging after a frame scanned with `st` over `timeline`.
  void update_charge(const SemSettings& st, const ScanTimeline& timeline, double tau_s);
  /// The handling model's inputs at time t: stage, commanded tip, actuation voltage.
  HandlingInputs handling_inputs(std::int64_t t) const;
  /// Moves the handling model (if any) to time t and takes its gap into the gripper geometry.
  void update_handling(std::int64_t t);
  /// Real tip height (um above the stage reference): the handling model's, else the command.
  double tip_height_um() const {
    return handling ? handling->tip_z_um() : gripper.height_mm * 1e3 - manip_um[2];
  }
  /// Top of the handling parts `poses` (HandlingModel::poses()) at a specimen point (sx, sy)
  /// and a gripper-frame point (gx, gy) in chamber height (um); -1e300 where there is none.
  double handling_height_um(const std::vector<PartPose>& poses, double sx, double sy, double gx,
                            double gy, double stage_z) const;
};

HandlingInputs World::Impl::handling_inputs(std::int64_t t) const {
  HandlingInputs in;
  in.time_s = t * 1e-9;
  for (int a = 0; a < 3; ++a) in.stage_um[a] = stage.displacement_um(a, t);
  in.gripper_um = {gripper.tip_x_um + manip_um[0], gripper.tip_y_um + manip_um[1],
                   gripper.height_mm * 1e3 - manip_um[2]};
  in.gripper_v = gripper_v;
  return in;
}

void World::Impl::update_handling(std::int64_t t) {
  if (!handling) return;
  handling->update(handling_inputs(t));
  gripper.opening_um = handling->gap_um();
}

double World::Impl::handling_height_um(const std::vector<PartPose>& poses, double sx, double sy,
                                       double gx, double gy, double stage_z) const {
  double h = -1e300;
  if (!handling) return h;
  const double half = 0.5 * handling->config().part_size_um;
  for (const PartPose& p : poses) {
    const double x = p.carried ? gx - gripper.tip_x_um - p.x_um : sx - p.x_um;
    const double y = p.carried ? gy - gripper.tip_y_um - p.y_um : sy - p.y_um;
    const double c = std::cos(p.rotation_rad), s = std::sin(p.rotation_rad);
    if (std::abs(c * x + s * y) <= half && std::abs(-s * x + c * y) <= half)
      h = std::max(h, stage_z + p.bottom_um + handling->config().part_thickness_um);
  }
  return h;
}

World::World(WorldConfig cfg)
    : cfg_(std::move(cfg)), curve_(cfg_.focus_curve_z0_mm > 0 ? cfg_.focus_curve_z0_mm : 10) {
  if (auto st = cfg_.validate()) throw std::invalid_argument(st.message());
  impl_ = std::make_unique<Impl>(cfg_);
  auto& s = impl_->s;
  const OperatingPoint op = operating_point(specimen_from_name(cfg_.specimen));
  s.magnification = op.magnification;
  s.aperture_um = op.aperture_um;
  s.beam_kv = op.beam_kv;
  s.bit_depth = cfg_.bit_depth;
  const bool handling = specimen_from_name(cfg_.specimen) == SpecimenKind::handling;
  if (impl_->specimen->has_gripper())
    impl_->gripper.height_mm =
        handling ? cfg_.handling.gripper_start_height_um * 1e-3 : cfg_.gripper_height_mm;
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
  if (handling) {
    auto& I = *impl_;
    I.gripper.finger_width_um = cfg_.handling.finger_width_um;
    I.gripper.opening_um = cfg_.handling.finger_gap_max_um;
    I.handling = std::make_unique<HandlingModel>(cfg_.handling, cfg_.seed, cfg_.stage_rotation_deg,
                                                 I.handling_inputs(now_ns()));
    I.sensor_rng.reseed(mix64(cfg_.seed, 0xF0CEull));
    I.update_handling(now_ns());
  }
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
  const double* f = const_cast<SemSettings&>(impl_->s).field(name);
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
  SemSettings n = impl_->s;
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

/// Bias (percent points) of the fault plan's ramps of `param` at t_s: each a step (duration 0)
/// or a linear ramp of `delta` from its start.
double ramp_bias(const std::vector<FaultPlan::Ramp>& ramps, std::string_view param, double t_s) {
  double d = 0;
  for (const auto& r : ramps) {
    if (r.param != param || t_s < r.start_s) continue;
    d += r.duration_s > 0 ? r.delta * std::min(1.0, (t_s - r.start_s) / r.duration_s) : r.delta;
  }
  return d;
}
}  // namespace

void World::set_stage_voltage_v(int axis, double v) {
  if (axis < 0 || axis > 2 || !std::isfinite(v)) return;
  v = std::clamp(v, cfg_.stage.u_min_v, cfg_.stage.u_max_v);
  std::lock_guard lk(mu_);
  const std::int64_t t = now_ns();
  impl_->stage_cmd_v[axis] = v;
  if (in_windows(cfg_.faults.stage_noop, t * 1e-9)) return;  // no-op actuator fault
  impl_->update_handling(t);  // up to the command: the stage moved the substrate till now
  impl_->stage.command(axis, v, t);
  impl_->update_handling(t);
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
  const std::int64_t t = now_ns();
  impl_->update_handling(t);
  impl_->manip_um[axis] += kStepUm[axis] * static_cast<double>(steps);
  impl_->update_handling(t);
}

void World::set_gripper_voltage_v(double v) {
  if (!std::isfinite(v)) return;
  v = std::clamp(v, 0.0, 150.0);
  std::lock_guard lk(mu_);
  impl_->update_handling(now_ns());
  impl_->gripper_v = v;
  impl_->gripper.opening_um = 30.0 * (1.0 - (v / 150.0) * (v / 150.0));
  impl_->update_handling(now_ns());
}

double World::gripper_force_sensor_v() const {
  std::lock_guard lk(mu_);
  if (impl_->handling) {
    impl_->update_handling(now_ns());
    const double noise = cfg_.handling.sensor_noise_un * impl_->sensor_rng.normal();
    return 0.02 * (impl_->handling->sensor_force_un() + noise);
  }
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
  return ramp_bias(cfg_.faults.ramps, "brightness", now_ns() * 1e-9);
}

// ---------------------------------------------------------------------------------------------
// Scanning a frame: job snapshot, line timeline, raster segments, detector, header and charging

namespace {

core::Error scan_interrupted() {
  return core::Error(core::Errc::cancelled, "sim: scan interrupted (shutdown)");
}

/// Probe and field of view at scan start; `g_fil` is the filament's emission factor.
Optics optics_at(const SemSettings& s, const WorldConfig& cfg, double wd_mm, double g_fil) {
  Optics o;
  o.pixel_um = s.pixel_um();
  o.render_um = s.raster_um();
  o.wd_mm = wd_mm;
  o.alpha = s.aperture_um * 1e-3 / (2 * o.wd_mm);
  o.current_pa = s.probe_current_pa * g_fil;
  o.d0_nm = probe_d0_nm(s.beam_kv, s.probe_current_pa, o.alpha, o.wd_mm, cfg.gun == "tungsten");
  o.rotation_deg = s.scan_rotation_deg + cfg.rotation_ref_deg * (std::sqrt(10.0 / o.wd_mm) - 1.0);
  return o;
}

/// The frame's provenance: the settings it was scanned with and when.
void fill_header(core::FrameHeader& h, const RenderJob& job, double wd_mm, std::int64_t start_ns,
                 std::int64_t end_ns) {
  const SemSettings& s = job.s;
  h.scan_start_ns = start_ns;
  h.scan_end_ns = end_ns;
  h.width = s.out_w();
  h.height = s.out_h();
  h.bit_depth = static_cast<int>(s.bit_depth);
  h.pixel_size_nm = job.o.pixel_um * 1e3;
  h.dwell_ns = s.dwell_ns;
  h.magnification = s.magnification;
  h.wd_mm = wd_mm;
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
}

}  // namespace

bool World::Impl::freeze_due(const FaultPlan& faults) const {
  return last_frame &&
         std::any_of(faults.freezes.begin(), faults.freezes.end(), [&](const auto& f) {
           return frames >= f.from_frame && frames < f.from_frame + f.count;
         });
}

core::FramePtr World::Impl::repeat_last_frame(bool real_time, std::int64_t t_end) {
  auto f = std::make_shared<core::Frame>(*last_frame);
  f->header.sequence = sequence++;
  ++frames;
  if (!real_time) vclock.set_ns(t_end);
  return f;
}

RenderJob World::Impl::snapshot(const WorldConfig& cfg, const core::FocusCurve& curve,
                                std::int64_t t0, core::FrameHeader& h) {
  RenderJob job;
  job.s = s;
  h.sequence = sequence++;
  h.settings_generation = generation;
  // Commanded stage position at scan start: the nominal linear voltage map (100 um over
  // -20..130 V).
  const double um_per_v = cfg.stage.travel_um / (cfg.stage.u_max_v - cfg.stage.u_min_v);
  h.stage.x_um = (stage_cmd_v[0] - cfg.stage.u_min_v) * um_per_v;
  h.stage.y_um = (stage_cmd_v[1] - cfg.stage.u_min_v) * um_per_v;
  h.stage.z_um = (stage_cmd_v[2] - cfg.stage.u_min_v) * um_per_v;

  const double g_fil = filament_factor(t0 * 1e-9 + cfg.filament_on_s, cfg.gun == "tungsten");
  job.o = optics_at(s, cfg, curve.wd_mm(focus_eff), g_fil);
  job.gain_current = g_fil;
  job.spec = specimen;
  job.has_gripper = specimen->has_gripper();
  update_handling(t0);
  job.grip = gripper;
  job.manip_z_um = manip_um[2];
  if (handling) {
    // The fingers at their real (contact-limited) height; the parts where the model has them.
    job.grip.height_mm = handling->tip_z_um() * 1e-3;
    job.manip_z_um = 0;
    const double half = 0.5 * handling->config().part_size_um;
    for (const PartPose& p : handling->poses()) {
      if (!p.carried) {
        job.placed.push_back({p.x_um, p.y_um, p.rotation_rad, half});
        continue;
      }
      job.carried.push_back(
          {gripper.tip_x_um + p.x_um, gripper.tip_y_um + p.y_um, p.rotation_rad, half});
      job.carried_top_um.push_back(stage.displacement_um(2, t0) + p.bottom_um +
                                   handling->config().part_thickness_um);
    }
  }
  job.specimen_wd_mm = cfg.specimen_wd_mm;
  job.stage_z_um = stage.displacement_um(2, t0);
  job.insulating = specimen->insulating();
  job.charge = charge;
  job.eff = cfg.collection_efficiency;
  job.det_noise = cfg.detector_noise;
  job.shot_noise = cfg.shot_noise;
  job.artefacts = cfg.artefacts;
  job.dark_um = cfg.dark_defocus_um;
  h.stigmator_x = s.stigmator_x;  // the setting, before it becomes um below
  h.stigmator_y = s.stigmator_y;
  // Stigmator percent -> um of focal split corrected.
  const auto astig = intrinsic_astigmatism_um(cfg, t0 * 1e-9, job.o.wd_mm, s.beam_kv);
  job.astig_x_um = astig[0];
  job.astig_y_um = astig[1];
  job.s.stigmator_x *= cfg.stigmator_um_per_pct;
  job.s.stigmator_y *= cfg.stigmator_um_per_pct;
  job.brightness = s.brightness + ramp_bias(cfg.faults.ramps, "brightness", t0 * 1e-9);
  job.contrast = s.contrast + ramp_bias(cfg.faults.ramps, "contrast", t0 * 1e-9);
  job.noise_seed = mix64(cfg.seed, 0xF7A3Eull, frames);
  // Contrast share of the pixel's own spot vs the preset's operating point (thesis 3.3.3,
  // fig. 3.16): the 512-px pixel size of this field against the SE2 spread at this kV.
  const double p512 = kPixelUmAtMag1 / s.magnification;
  if (p512 != ref_pixel512_um || s.beam_kv != ref_kv)
    job.contrast_k =
        pixel_contrast_share(p512, specimen->se2_spread_um(s.beam_kv), specimen->se2_fraction()) /
        ref_contrast_share;
  return job;
}

LineState World::Impl::line_state(std::int64_t t, double cp, double sp) const {
  LineState ls;
  double dx, dy;
  drift.displacement_nm(t * 1e-9, dx, dy);
  const double sx = stage.displacement_um(0, t), sy = stage.displacement_um(1, t);
  ls.spec_x_um = cp * sx - sp * sy + dx * 1e-3;
  ls.spec_y_um = sp * sx + cp * sy + dy * 1e-3;
  ls.grip_x_um = manip_um[0] + dx * 1e-3;
  ls.grip_y_um = manip_um[1] + dy * 1e-3;
  return ls;
}

void World::Impl::update_charge(const SemSettings& st, const ScanTimeline& timeline, double tau_s) {
  // Charge builds with dose (faster at high magnification: dose per area) and leaks away.
  const double dt_idle = std::max(0.0, (timeline.start_ns() - charge_t_ns) * 1e-9);
  charge *= std::exp(-dt_idle / (10 * tau_s));
  const double rate =
      (st.probe_current_pa / 20.0) * (st.magnification / 500.0) * (st.magnification / 500.0);
  charge = 1 - (1 - charge) * std::exp(-timeline.frame_ns() * 1e-9 * std::min(rate, 100.0) / tau_s);
  charge_t_ns = timeline.end_ns();
}

template <class Done>
bool World::sleep_until(Done&& done) const {
  while (!done()) {
    if (interrupted_) return false;
    std::this_thread::sleep_for(std::chrono::microseconds(200));
  }
  return true;
}

void World::interrupt() { interrupted_ = true; }

core::Result<core::FramePtr> World::acquire() {
  if (interrupted_) return scan_interrupted();
  std::lock_guard acq(impl_->acquire_mu);
  const auto wall_start = std::chrono::steady_clock::now();
  auto frame = std::make_shared<core::Frame>();
  ScanTimeline timeline;
  RenderJob job;
  core::FramePtr frozen;
  std::chrono::steady_clock::duration repeat_wall{};
  {
    // Everything the frame is scanned with is taken here, in one critical section with its
    // sequence number and settings generation: a parameter set while the scan runs applies
    // from the next frame, whose number the image server reports as effective_from_sequence.
    std::lock_guard lk(mu_);
    auto& I = *impl_;
    timeline = ScanTimeline(I.s, cfg_.pixel_dead_ns, cfg_.line_dead_ns, now_ns());
    if (I.freeze_due(cfg_.faults)) {
      // Frozen-frame fault: the previous image again, with a new sequence number.
      repeat_wall = I.last_render_wall;
      frozen = I.repeat_last_frame(cfg_.real_time, timeline.end_ns());
    } else {
      job = I.snapshot(cfg_, curve_, timeline.start_ns(), frame->header);
    }
  }
  if (frozen) {
    // A repeated frame takes as long as a scan: frame time on the real-time clock, and on the
    // virtual clock the wall time the repeated image took to render. Returned at once, a frozen
    // stream was a busy loop publishing tens of thousands of frames a second, which starved the
    // image server's network thread so that under load no frame reached a subscriber for
    // seconds.
    const auto pace_until = wall_start + repeat_wall;
    if (!sleep_until([&] {
          return cfg_.real_time ? now_ns() >= timeline.end_ns()
                                : std::chrono::steady_clock::now() >= pace_until;
        }))
      return scan_interrupted();
    return frozen;
  }

  Truth::Noise noise;
  auto snr_db = scan_lines(job, timeline, frame->image, noise);
  if (!snr_db) return snr_db.error();
  const std::int64_t header_origin = cfg_.real_time ? impl_->epoch_origin_ns : 0;
  fill_header(frame->header, job, curve_.wd_mm(job.s.focus_pos),
              timeline.start_ns() + header_origin, timeline.end_ns() + header_origin);
  {
    std::lock_guard lk(mu_);
    auto& I = *impl_;
    ++I.frames;
    I.last_snr_db = *snr_db;
    I.last_noise = noise;
    I.last_residual_astig_um = {job.astig_x_um - job.s.stigmator_x,
                                job.astig_y_um - job.s.stigmator_y};
    if (job.insulating) I.update_charge(job.s, timeline, cfg_.charging_tau_s);
    I.last_frame = frame;
    I.last_render_wall = std::chrono::steady_clock::now() - wall_start;
    if (!cfg_.real_time && I.vclock.now_ns() < timeline.end_ns())
      I.vclock.set_ns(timeline.end_ns());
  }
  if (cfg_.real_time && !sleep_until([&] { return now_ns() >= timeline.end_ns(); }))
    return scan_interrupted();
  return core::FramePtr(frame);
}

core::Result<double> World::scan_lines(const RenderJob& job, const ScanTimeline& timeline,
                                       cv::Mat& image, Truth::Noise& noise) {
  const SemSettings& s = job.s;
  const int W = s.out_w(), H = s.out_h();
  const int n_fp = timeline.frame_passes(), n_lp = timeline.line_passes();
  const double phi = cfg_.stage_rotation_deg * kDeg, cp = std::cos(phi), sp = std::sin(phi);
  auto line_state = [&](std::int64_t t) { return impl_->line_state(t, cp, sp); };
  RasterSegments& segments = impl_->segments;
  segments.begin_frame(job);
  // all_ls[(fp * H + j) * n_lp + lp]: on the virtual clock, the line state of every pass of
  // every line, known before the scan.
  std::vector<LineState> all_ls, chunk_ls;
  if (!cfg_.real_time) {
    std::lock_guard lk(mu_);
    all_ls.reserve(static_cast<std::size_t>(H) * static_cast<std::size_t>(timeline.passes()));
    for (int fp = 0; fp < n_fp; ++fp) timeline.sample(fp, 0, H, line_state, all_ls);
    segments.set_motion_margin(&all_ls);
  }
  image.create(H, W, s.bit_depth == 16 ? CV_16UC1 : CV_8UC1);
  const FrameArtefacts artefacts(job.artefacts, job.noise_seed, n_fp, H, n_lp);
  Detector detector(job, timeline, artefacts);
  std::vector<float> clean(static_cast<std::size_t>(W));
  constexpr int kChunk = 32;
  for (int fp = 0; fp < n_fp; ++fp) {
    for (int jc = 0; jc < H; jc += kChunk) {
      const int je = std::min(H, jc + kChunk);
      chunk_ls.clear();
      if (cfg_.real_time) {
        // Lines are "scanned" as wall time passes, so devices moving meanwhile show in the frame.
        const auto t_chunk = timeline.pass_time(fp, jc, 0);
        if (!sleep_until([&] { return now_ns() >= t_chunk; })) return scan_interrupted();
        std::lock_guard lk(mu_);
        timeline.sample(fp, jc, je, line_state, chunk_ls);
      } else {
        const auto a = static_cast<std::ptrdiff_t>((static_cast<std::size_t>(fp) * H + jc) * n_lp);
        const auto b = static_cast<std::ptrdiff_t>((static_cast<std::size_t>(fp) * H + je) * n_lp);
        chunk_ls.assign(all_ls.begin() + a, all_ls.begin() + b);
      }
      for (int j = jc; j < je; ++j) {
        for (int lp = 0; lp < n_lp; ++lp) {
          LineState& L = chunk_ls[static_cast<std::size_t>((j - jc) * n_lp + lp)];
          L.jitter_px = artefacts.at(fp, j, lp).jitter_px;
          segments.render_line(L, j, clean.data());
          detector.measure_pass(clean.data(), j, fp, lp);
        }
        detector.end_line(j, fp, image);
      }
    }
  }
  noise = detector.noise();
  return detector.snr_db();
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
  const SemSettings& s = I.s;
  Truth t;
  const std::int64_t now = now_ns();
  impl_->update_handling(now);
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
      h = I.tip_height_um();
      wd = cfg_.specimen_wd_mm - h * 1e-3;
    }
    if (I.handling) {
      const double hp = I.handling_height_um(I.handling->poses(), cx, cy, gx + g.tip_x_um,
                                             gy + g.tip_y_um, t.stage_um[2]);
      if (!on_finger && hp > h + t.stage_um[2]) {
        h = hp - t.stage_um[2];
        wd = cfg_.specimen_wd_mm - hp * 1e-3;
      }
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
  t.noise = I.last_noise;
  t.astig_um = intrinsic_astigmatism_um(cfg_, t.time_s, t.focal_plane_wd_mm, s.beam_kv);
  const double k = cfg_.stigmator_um_per_pct;
  const double nan = std::numeric_limits<double>::quiet_NaN();
  t.best_stigmator_x = k > 0 ? t.astig_um[0] / k : nan;
  t.best_stigmator_y = k > 0 ? t.astig_um[1] / k : nan;
  t.residual_astig_xy_um = I.last_residual_astig_um;
  t.residual_astig_um = std::hypot(t.residual_astig_xy_um[0], t.residual_astig_xy_um[1]);
  t.residual_astig_pct = k > 0 ? t.residual_astig_um / k : nan;
  t.gripper_um = {I.gripper.tip_x_um + I.manip_um[0], I.gripper.tip_y_um + I.manip_um[1],
                  I.tip_height_um()};
  t.gripper_opening_um = I.gripper.opening_um;
  return t;
}

DriftTruth World::drift_at(double frame_time_s) const {
  std::lock_guard lk(mu_);
  const auto& I = *impl_;
  const SemSettings& s = I.s;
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

HandlingTruth World::handling_truth() const {
  std::lock_guard lk(mu_);
  if (!impl_->handling) return {};
  impl_->update_handling(now_ns());
  return impl_->handling->truth();
}

namespace {
const char* part_state_name(PartState s) {
  switch (s) {
    case PartState::on_substrate:
      return "on_substrate";
    case PartState::held:
      return "held";
    case PartState::stuck:
      return "stuck";
    case PartState::dropped:
      return "dropped";
  }
  return "?";
}

nlohmann::json handling_json(const HandlingTruth& h) {
  nlohmann::json parts = nlohmann::json::array(), events = nlohmann::json::array();
  for (const PartTruth& p : h.parts)
    parts.push_back({{"id", p.id},
                     {"x_um", p.x_um},
                     {"y_um", p.y_um},
                     {"z_um", p.z_um},
                     {"rotation_deg", p.rotation_deg},
                     {"state", part_state_name(p.state)}});
  for (const ContactEvent& e : h.events)
    events.push_back(
        {{"time_s", e.time_s}, {"kind", e.kind}, {"part", e.part}, {"force_un", e.force_un}});
  return {{"parts", std::move(parts)},
          {"gripper_um", h.gripper_um},
          {"gap_um", h.gap_um},
          {"finger_force_un", h.finger_force_un},
          {"grip_force_un", h.grip_force_un},
          {"max_finger_force_un", h.max_finger_force_un},
          {"held_part", h.held_part},
          {"stuck_part", h.stuck_part},
          {"collision", h.collision},
          {"events", std::move(events)}};
}
}  // namespace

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
  j["noise"] = {{"white_std", t.noise.white_std},
                {"line_offset_std", t.noise.line_offset_std},
                {"line_gain_std", t.noise.line_gain_std},
                {"hum_std", t.noise.hum_std},
                {"total_std", t.noise.total_std},
                {"line_noise_fraction", t.noise.line_noise_fraction},
                {"scan_correlation", t.noise.scan_correlation},
                {"jitter_px_rms", t.noise.jitter_px_rms}};
  j["image_rotation_deg"] = t.image_rotation_deg;
  j["stage_rotation_deg"] = t.stage_rotation_deg;
  j["probe_diameter_nm"] = t.probe_diameter_nm;
  j["beam_current_pa"] = t.beam_current_pa;
  j["depth_of_focus_um"] = t.depth_of_focus_um;
  j["semi_angle_mrad"] = t.semi_angle_mrad;
  j["astig_um"] = t.astig_um;
  j["best_stigmator_x"] = t.best_stigmator_x;
  j["best_stigmator_y"] = t.best_stigmator_y;
  j["residual_astig_xy_um"] = t.residual_astig_xy_um;
  j["residual_astig_um"] = t.residual_astig_um;
  j["residual_astig_pct"] = t.residual_astig_pct;
  j["gripper_um"] = t.gripper_um;
  j["gripper_opening_um"] = t.gripper_opening_um;
  j["frames"] = t.frames;
  j["specimen_wd_mm"] = cfg_.specimen_wd_mm;
  j["specimen"] = cfg_.specimen;
  j["seed"] = cfg_.seed;
  if (impl_->handling) j["handling"] = handling_json(handling_truth());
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
  const SemSettings& s = I.s;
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
  impl_->update_handling(now);
  const auto& g = I.gripper;
  const double tip_h = I.tip_height_um();
  const std::vector<PartPose> poses = I.handling ? I.handling->poses() : std::vector<PartPose>{};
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
          h = tip_h;
        else if (I.handling)
          h = std::max(h, I.handling_height_um(poses, cx - Dx, cy - Dy, gx + g.tip_x_um,
                                               gy + g.tip_y_um, sz));
      }
      out.at<float>(j, i) = static_cast<float>(h);
    }
  return out;
}

// ---------------------------------------------------------------------------------------------
// External scan support (world_beam.cpp samples the detector with these)

RenderJob World::beam_job(std::int64_t t0_ns) const {
  std::lock_guard lk(mu_);
  auto& I = *impl_;
  // The frame header and its sequence number are not wanted: the image server numbers an
  // external scan's frames.
  const std::uint64_t sequence = I.sequence;
  core::FrameHeader unused;
  RenderJob job = I.snapshot(cfg_, curve_, t0_ns, unused);
  I.sequence = sequence;
  return job;
}

LineState World::beam_line_state(std::int64_t t_ns) const {
  std::lock_guard lk(mu_);
  const double phi = cfg_.stage_rotation_deg * kDeg;
  return impl_->line_state(t_ns, std::cos(phi), std::sin(phi));
}

void World::record_external_frame(double snr_db) {
  std::lock_guard lk(mu_);
  ++impl_->frames;
  impl_->last_snr_db = snr_db;
}

double World::best_focus_step_for_region(const cv::Rect& roi) const {
  const cv::Mat hm = true_height_map_um();
  const cv::Rect r = roi & cv::Rect(0, 0, hm.cols, hm.rows);
  if (r.area() == 0) return truth().best_focus_step;
  const double h = cv::mean(hm(r))[0];
  return curve_.step_for_wd(cfg_.specimen_wd_mm - h * 1e-3);
}

}  // namespace semservo::sim
