#pragma once
/// The simulated SEM: one World object holding specimen, beam, scan, focus, drift, piezo stage,
/// gripper/manipulator, clock, noise and fault plan, with ground truth for tests.
#include <array>
#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <opencv2/core.hpp>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "semservo/core/error.hpp"
#include "semservo/core/focus_curve.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/sim/drift.hpp"
#include "semservo/sim/handling.hpp"
#include "semservo/sim/piezo_stage.hpp"
#include "semservo/sim/specimen.hpp"

namespace semservo::sim {

struct RenderJob;
struct LineState;
class ScanTimeline;

/// Scriptable faults ("unstable conditions", broken links and actuators).
struct FaultPlan {
  struct Freeze {
    std::uint64_t from_frame = 0;  ///< 0-based index of the first repeated frame
    std::uint64_t count = 1;       ///< how many frames repeat the previous image
  };
  /// Brightness/contrast change: a step (duration 0) or linear ramp of `delta` percent points.
  struct Ramp {
    std::string param;  ///< "brightness" or "contrast"
    double start_s = 0, duration_s = 0, delta = 0;
  };
  struct Window {
    double start_s = 0, end_s = 1e300;
  };
  std::vector<Freeze> freezes;
  std::optional<std::uint64_t> drop_connection_after_frames;  ///< flag for the image server
  std::vector<Ramp> ramps;
  std::vector<Window> stage_noop;  ///< stage ignores voltage commands in these windows
  std::vector<Vibration> vibrations;

  /// Parses `[[freeze]]`, `drop_connection_after_frames`, `[[ramp]]`, `[[stage_noop]]`,
  /// `[[vibration]]` tables (see docs/simulator.md). Errors name the key and value.
  static core::Result<FaultPlan> from_toml_string(std::string_view text);
  static core::Result<FaultPlan> from_toml_file(const std::string& path);
};

/// Artefacts of a real SEM's fast scan and detector chain, each off by default (thesis eq. 2.2
/// places them in scan time). Offsets and hum are in the signal units of `detector_noise`.
/// Preset "fast_scan_real_detector" turns them all on at a level seen on real fast scans.
struct ScanArtefacts {
  double line_offset_sd = 0;     ///< per-line offset (beam current / detector drift), sd
  double line_gain_sd = 0;       ///< per-line relative gain change, sd (0.02 = 2 %)
  double jitter_px_rms = 0;      ///< line-start position error along x, RMS in pixels
  double hum_amplitude = 0;      ///< mains pickup added to the signal, amplitude
  double hum_hz = 50;            ///< mains frequency
  double hum_phase_rad = 0;      ///< phase at world time 0 (free-running) or each line start
  bool hum_line_locked = false;  ///< line trigger locked to the mains: same phase every line
  double bandwidth_hz = 0;       ///< detector/amplifier bandwidth, causal along the scan; 0 = none

  /// "none" or "fast_scan_real_detector"; throws std::invalid_argument naming the choices.
  static ScanArtefacts preset(const std::string& name);
};

/// Everything that configures a World. Defaults: warmed-up tungsten SEM, virtual clock,
/// thesis drift, gold on carbon at 10,000x.
struct WorldConfig {
  std::string specimen = "gold_on_carbon";
  std::uint64_t seed = 1;
  bool real_time = false;
  std::string drift = "thesis";        ///< none | thesis | strong
  std::string gun = "tungsten";        ///< tungsten | feg
  double filament_on_s = 3600;         ///< seconds since filament switch-on when the world starts
  double specimen_wd_mm = 10;          ///< pole piece -> stage reference surface at stage z = 0
  double stage_rotation_deg = 2;       ///< stage axes relative to the scan axes
  double collection_efficiency = 0.5;  ///< detected SE per emitted SE (x DQE)
  double detector_noise = 0.02;        ///< Gaussian detector noise std (signal units) at 1 us dwell
  bool shot_noise = true;
  int bit_depth = 8;                      ///< 8 or 16
  double pixel_dead_ns = 0;               ///< t_d in eq. 2.2
  double line_dead_ns = 440'000;          ///< t_ld in eq. 2.2 (3.1 fps at 512 x 512, 360 ns)
  double lens_hysteresis_steps = 0.5;     ///< width of the objective-lens play, in focus steps
  double rotation_ref_deg = 2;            ///< image rotation theta = ref * (sqrt(10 mm / WD) - 1)
  double astig_x_um = 0, astig_y_um = 0;  ///< intrinsic astigmatism (focal split), um
  double stigmator_um_per_pct = 1.0;      ///< focal split corrected per stigmator percent
  /// Intrinsic astigmatism as magnitude (focal split, um) and line-focus angle, added to
  /// (astig_x_um, astig_y_um) as astig_um (cos 2 angle, sin 2 angle); both at the reference lens
  /// (WD 10 mm, 15 kV) at world time 0. Its model (docs/simulator.md, "Astigmatism"): the split
  /// scales with (WD / 10 mm)^astig_wd_exponent and (15 kV / beam_kv)^astig_kv_exponent, grows
  /// by astig_growth_per_h of itself per hour and its line foci turn by astig_drift_deg_per_h.
  double astig_um = 0, astig_angle_deg = 0;
  double astig_drift_deg_per_h = 10;  ///< slow turn of the astigmatism (aperture contamination)
  double astig_growth_per_h = 0.05;   ///< slow growth, relative per hour
  double astig_wd_exponent = 1;       ///< focal split ~ focal length of the lens
  double astig_kv_exponent = 1;       ///< an electrostatic (charged contamination) source ~ 1/V
  /// Sets the astigmatism keys of a named preset: "none" (no intrinsic astigmatism) or
  /// "visible_10kx" (150 um at 30 deg, 5 um per stigmator %: at 10,000x, 512 px, a frame at the
  /// best focus and the stigmators at 0 is visibly smeared; see docs/simulator.md). Throws
  /// std::invalid_argument naming the choices. TOML: `astigmatism = "<name>"`, applied before
  /// the explicit keys.
  void apply_astigmatism_preset(const std::string& name);
  double dark_defocus_um = 10;    ///< signal falls as 1/sqrt(1 + (blur / this)^2)
  double focus_curve_z0_mm = 10;  ///< curvature of the focus curve (core::FocusCurve)
  double gripper_height_mm = 3;   ///< gripper tip above the stage reference
  double magnification = 0;       ///< initial magnification; 0 = the specimen preset's
  double charging_tau_s = 20;     ///< insulator charging time constant under the beam
  ScanArtefacts artefacts;        ///< `[artefacts]` sub-table (`preset = "..."` + keys)
  PiezoStageConfig stage;
  FaultPlan faults;
  /// `[handling]` sub-table: parts, fingers and contacts of the "handling" preset
  /// (docs/simulator.md, "Micro-handling"); ignored by the other presets.
  HandlingConfig handling;

  /// Keys mirror the field names; `[stage]` and `[faults]` sub-tables, or `fault_plan = "path"`.
  static core::Result<WorldConfig> from_toml_string(std::string_view text);
  static core::Result<WorldConfig> from_toml_file(const std::string& path);
  /// The `[sim]` table of a larger file (the image server's TOML); defaults when it is absent.
  static core::Result<WorldConfig> from_section_of_file(const std::string& path,
                                                        const std::string& section = "sim");
  /// Checks names and ranges; the error names the field, the value and what is allowed.
  core::Status validate() const;
};

/// Ground truth at the time of the query. Only tests and tools may act on it.
struct Truth {
  double time_s = 0;
  double best_focus_step = 0;    ///< focus step that focuses the field centre
  double wd_mm = 0;              ///< true pole piece -> surface distance at the field centre
  double focal_plane_wd_mm = 0;  ///< electronic WD in force (after lens hysteresis)
  double height_um = 0;          ///< surface height at the field centre above the stage ref.
  std::array<double, 3> stage_um{};
  std::array<double, 3> stage_voltage_v{};
  std::array<double, 2> drift_nm{};
  std::array<double, 2> drift_px{};  ///< drift in image pixels (scan axes)
  double pixel_size_nm = 0;
  /// True SNR of the last frame as delivered: std(clean) / std(image - clean), where clean is
  /// the noise-free pixel clipped and quantised like the image (a noise-free twin's frame).
  double snr_db = 0;
  /// Noise of the last frame split by source: std of each part in grey levels of the delivered
  /// image (white = shot + detector; where a pixel clips each source keeps its share of what
  /// is left, so the parts add up to total_std), the row-stripe share of the noise variance (var
  /// over rows of each row's mean noise / total noise var) and the lag-1 correlation of the
  /// noise along the scan (each row's mean removed: the stripes are in line_noise_fraction).
  /// Jitter moves where the beam samples, so it is signal (as drift is): its RMS in px (over the
  /// frame's line passes) is reported, its variance is not in snr_db.
  struct Noise {
    double white_std = 0, line_offset_std = 0, line_gain_std = 0, hum_std = 0, total_std = 0;
    double line_noise_fraction = 0;
    double scan_correlation = 0;
    double jitter_px_rms = 0;
  } noise;
  double image_rotation_deg = 0;  ///< scan rotation + lens rotation
  double stage_rotation_deg = 0;
  double probe_diameter_nm = 0;  ///< in-focus probe (FWHM)
  double beam_current_pa = 0;    ///< after filament evolution
  double depth_of_focus_um = 0;  ///< eq. 4.2 with delta = pixel size
  double semi_angle_mrad = 0;
  /// Astigmatism now (focal split components, um, in stigmator axes) at the lens setting and
  /// kV in force, and the stigmator settings (%) that cancel it now.
  std::array<double, 2> astig_um{};
  double best_stigmator_x = 0, best_stigmator_y = 0;
  /// Residual astigmatism of the last frame (intrinsic minus the stigmators' correction when it
  /// was scanned): components and magnitude (um), and magnitude in stigmator % (|.| / k).
  std::array<double, 2> residual_astig_xy_um{};
  double residual_astig_um = 0, residual_astig_pct = 0;
  std::array<double, 3> gripper_um{};
  double gripper_opening_um = 0;
  std::uint64_t frames = 0;
};

/// True drift at one time of the frames' clock.
struct DriftTruth {
  double time_s = 0;  ///< as asked: FrameHeader time (scan_start_ns, scan_end_ns) in s
  std::array<double, 2> drift_nm{};
  std::array<double, 2>
      drift_px{};  ///< in image pixels (scan axes) at the current pixel size and rotation
};

/// The simulated microscope. Thread safety: every public member locks one internal mutex, so
/// devices, the scan controller and truth queries may run on different threads; acquire()
/// renders outside the lock, re-locking briefly per block of scan lines.
class World {
 public:
  explicit World(WorldConfig cfg);  ///< throws std::invalid_argument on an invalid config
  static core::Result<std::shared_ptr<World>> create(WorldConfig cfg);
  ~World();
  World(const World&) = delete;
  World& operator=(const World&) = delete;

  // --- SEM parameters (names and ranges: hw::scan_param_specs(), plus "bit_depth") ---
  core::Result<double> get_param(std::string_view name) const;
  /// Validates against the spec and cross-parameter limits; refused values change nothing.
  core::Status set_param(std::string_view name, double value);
  std::uint64_t settings_generation() const;
  std::uint64_t next_sequence() const;

  /// Scans one frame (thesis eq. 2.2 sets its duration) and advances the clock (or sleeps in
  /// real-time mode until the scan would end).
  core::Result<core::FramePtr> acquire();

  // --- device-facing API (fake serial devices) ---
  void set_stage_voltage_v(int axis, double v);  ///< axis 0,1,2 = x,y,z; clamped to -20..130 V
  double stage_voltage_v(int axis) const;
  /// MM3A coarse steps: 50 nm in x/y, 20 nm in z (positive z lowers the tip; with the
  /// "handling" preset a contact stops the tip and the further steps press on it).
  void move_manipulator_steps(int axis, long steps);
  void set_gripper_voltage_v(double v);  ///< 0..150 V closes the jaws from 30 um to 0
  /// 20 mV per uN of finger force; "handling": the model's finger force plus the sensor's
  /// noise (HandlingConfig::sensor_noise_un), a fresh draw each reading.
  double gripper_force_sensor_v() const;

  // --- time ---
  std::int64_t now_ns() const;
  /// Moves the clock forward (virtual mode) or offsets it (real-time mode): fast-forward for
  /// filament warm-up, drift and creep.
  void advance_time_s(double s);
  bool real_time() const { return cfg_.real_time; }

  /// Wakes a real-time acquire() waiting out its scan; it and every later one return
  /// Errc::cancelled (shutdown).
  void interrupt();

  // --- faults ---
  bool connection_should_drop() const;  ///< true once the fault plan's frame count is reached

  // --- truth (tests and tools only) ---
  Truth truth() const;
  /// Parts, gripper, finger forces and contact events of the "handling" preset now (empty for
  /// the other presets); also truth_json()'s "handling".
  HandlingTruth handling_truth() const;
  /// With `drift_at_s` (times of the frames' clock): also "drift_at", one DriftTruth each.
  std::string truth_json(const std::vector<double>& drift_at_s = {}) const;
  /// True drift at a frame time (FrameHeader scan_start_ns / scan_end_ns, in s), so a drift
  /// estimate is compared with the drift when its frames were scanned, not when truth was asked.
  DriftTruth drift_at(double frame_time_s) const;
  /// True top-surface height (um) under every pixel of the current scan geometry (CV_32F).
  cv::Mat true_height_map_um() const;
  /// Focus step that focuses the mean surface height inside roi (pixels of the scan area).
  double best_focus_step_for_region(const cv::Rect& roi) const;
  /// Stage displacement (um) in stage axes at the current time.
  std::array<double, 3> true_stage_um() const;
  const core::FocusCurve& focus_curve() const { return curve_; }
  const WorldConfig& config() const { return cfg_; }
  /// Current bias of the fault plan's brightness/contrast ramps (percent points).
  double fault_brightness_delta() const;

  // --- external scan (world_beam.cpp): the detector sampled where a DAQ puts the beam ---
  /// One beam position in field fractions: -1..1 spans the full field width at the
  /// magnification in force (y the same length, so the field is square), x right, y down, in
  /// the scan coils' axes (the lens rotation turns them on the specimen).
  struct BeamPoint {
    float x = 0, y = 0;
  };
  /// The detector's video level (0 black .. 1 white, before clipping) of samples i = 0..n-1,
  /// sample i with the beam at pos[i] during [t0_ns + i dt_ns, t0_ns + (i + 1) dt_ns):
  /// `measured` with the shot noise of the electrons collected in dt_ns and the detector noise
  /// of that bandwidth, `clean` its noise-free twin. The specimen, stage, drift, gripper, focus,
  /// astigmatism, charging, beam current, brightness and contrast are rendered as acquire()
  /// renders them, on a grid of `raster_width` positions over the field width (pass the scan's
  /// pixel pitch); the World's own scan parameters (size, dwell, repeats, scan rotation, beam
  /// shift) are not used: the waveform carries the geometry. `noise_seed` picks the noise draws.
  /// Moves no clock. Errors name a size mismatch or an impossible raster_width or dt_ns.
  core::Status sample_beam(std::span<const BeamPoint> pos, std::int64_t t0_ns, double dt_ns,
                           double raster_width, std::uint64_t noise_seed, std::span<float> measured,
                           std::span<float> clean) const;
  /// Counts a frame scanned from outside (an external scan) and records its true SNR (dB,
  /// from its noise-free twin), so truth() answers for it as for an acquired frame.
  void record_external_frame(double snr_db);

 private:
  struct Impl;
  /// Renders the frame's lines pass by pass at the times `timeline` scans them; returns the
  /// truth's SNR of the delivered image and its noise by source (Errc::cancelled when
  /// interrupted in real time).
  core::Result<double> scan_lines(const RenderJob& job, const ScanTimeline& timeline,
                                  cv::Mat& image, Truth::Noise& noise);
  /// The render job of an external-scan sample at t0_ns (world_beam.cpp uses it): the job a
  /// frame starting then would get, without taking a sequence number.
  RenderJob beam_job(std::int64_t t0_ns) const;
  /// Scene displacement (stage, drift, manipulator) at time t_ns, as acquire() samples it.
  LineState beam_line_state(std::int64_t t_ns) const;
  /// Sleeps in 200 us steps until done(); false once interrupt() was called.
  template <class Done>
  bool sleep_until(Done&& done) const;

  std::unique_ptr<Impl> impl_;
  WorldConfig cfg_;
  core::FocusCurve curve_;
  mutable std::mutex mu_;
  std::atomic<bool> interrupted_{false};
};

}  // namespace semservo::sim
