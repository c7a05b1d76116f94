#pragma once
/// Internal to semservo::sim: the SEM parameters in force and the job snapshot a frame is
/// scanned with (World::acquire takes it in one critical section at scan start).
#include <cmath>
#include <cstdint>
#include <memory>
#include <string_view>
#include <utility>
#include <vector>

#include "semservo/sim/specimen.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {

constexpr double kPixelUmAtMag1 = 212.3;  // pixel size (um) x magnification at 512 px width
constexpr double kDeg = M_PI / 180.0;

/// The SEM parameters (hw::scan_param_specs() plus "bit_depth") with the scan geometry they set.
struct SemSettings {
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

struct Optics {
  double pixel_um = 0;   ///< frame pixel: raster pixel x scan step
  double render_um = 0;  ///< raster pixel: the grid the specimen and the probe are rendered on
  double wd_mm = 0, alpha = 0, d0_nm = 0, rotation_deg = 0, current_pa = 0;
  double dof_um = 0;
};

/// Everything a frame is scanned with, taken at scan start: a parameter set while the scan runs
/// applies from the next frame.
struct RenderJob {
  SemSettings s;
  Optics o;
  std::shared_ptr<const Specimen> spec;
  bool has_gripper = false;
  GripperGeometry grip;
  double specimen_wd_mm = 10, stage_z_um = 0, manip_z_um = 0;
  /// The "handling" preset: parts on the substrate (specimen frame), parts held or stuck
  /// (gripper frame, as grip.tip_x_um) and the chamber height of each carried part's top.
  std::vector<PlacedPart> placed, carried;
  std::vector<double> carried_top_um;
  double charge = 0, eff = 0.5, det_noise = 0.02, dark_um = 10, gain_current = 1;
  bool shot_noise = true, insulating = false;
  double astig_x_um = 0, astig_y_um = 0;
  double brightness = 50, contrast = 50;
  std::uint64_t noise_seed = 1;
  double contrast_k = 1;    ///< pixel contrast share relative to the preset's operating point
  ScanArtefacts artefacts;  ///< line offset/gain, jitter, hum, detector bandwidth (all off: none)
};

/// Where the scene is while one line pass is scanned.
struct LineState {
  double spec_x_um = 0, spec_y_um = 0;  ///< chamber displacement of the specimen (stage + drift)
  double grip_x_um = 0, grip_y_um = 0;  ///< chamber displacement of the gripper (manip + drift)
  /// Line-start position error along x (frame px): where the beam samples, so it is signal.
  double jitter_px = 0;
};

}  // namespace semservo::sim
