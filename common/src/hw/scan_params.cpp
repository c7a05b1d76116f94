#include <algorithm>
#include <cmath>

#include <fmt/format.h>

#include "semservo/hw/scan_controller.hpp"

namespace semservo::hw {

const std::vector<ParamSpec>& scan_param_specs() {
  // Never destroyed: daemon threads look parameters up until the process is gone.
  static const std::vector<ParamSpec>& specs = *new std::vector<ParamSpec>{
      {"magnification",
       "x",
       10,
       1'000'000,
       false,
       {},
       "magnification (pixel size = 212.3 um / mag at 512 px)"},
      {"focus_step", "step", 0, 4095, true, {}, "objective lens focus step"},
      {"wd_mm",
       "mm",
       1,
       50,
       false,
       {},
       "electronic working distance (set through the focus curve)"},
      {"dwell_ns", "ns", 50, 1'000'000, false, {}, "dwell time per pixel"},
      {"width", "px", 8, 16384, true, {}, "image width"},
      {"height", "px", 8, 16384, true, {}, "image height"},
      {"scan_x", "px", 0, 16383, true, {}, "reduced scan area: left offset"},
      {"scan_y", "px", 0, 16383, true, {}, "reduced scan area: top offset"},
      {"scan_w", "px", 0, 16384, true, {}, "reduced scan area: width (0 = full frame)"},
      {"scan_h", "px", 0, 16384, true, {}, "reduced scan area: height (0 = full frame)"},
      {"scan_step",
       "px",
       1,
       256,
       true,
       {},
       "scan step: every k-th raster position in x and y (frame pixel = k x raster pixel)"},
      {"line_repeat", "", 1, 64, true, {}, "line averaging count"},
      {"frame_repeat", "", 1, 64, true, {}, "frame averaging count"},
      {"scan_rotation_deg", "deg", -180, 180, false, {}, "scan rotation"},
      {"brightness", "%", 0, 100, false, {}, "detector offset"},
      {"contrast", "%", 0, 100, false, {}, "detector gain"},
      {"beam_kv", "kV", 0.3, 30, false, {}, "accelerating voltage"},
      {"probe_current_pa", "pA", 1, 100'000, false, {}, "probe current"},
      {"aperture_um", "um", 30, 100, false, {30, 50, 70, 100}, "objective aperture diameter"},
      {"stigmator_x", "%", -100, 100, false, {}, "stigmator x"},
      {"stigmator_y", "%", -100, 100, false, {}, "stigmator y"},
      {"beam_shift_x_um", "um", -50, 50, false, {}, "beam shift (scan offset) x"},
      {"beam_shift_y_um", "um", -50, 50, false, {}, "beam shift (scan offset) y"},
  };
  return specs;
}

const ParamSpec* find_param_spec(std::string_view name) {
  const auto& s = scan_param_specs();
  auto it = std::find_if(s.begin(), s.end(), [&](const ParamSpec& p) { return p.name == name; });
  return it == s.end() ? nullptr : &*it;
}

core::Status validate_param(const ParamSpec& spec, double value) {
  using core::Errc;
  if (!std::isfinite(value))
    return {Errc::invalid_argument,
            fmt::format("{}: value {} is not a finite number", spec.name, value)};
  if (spec.integer && value != std::floor(value))
    return {Errc::invalid_argument,
            fmt::format("{}: value {} must be a whole number", spec.name, value)};
  if (!spec.allowed.empty()) {
    if (std::find(spec.allowed.begin(), spec.allowed.end(), value) == spec.allowed.end())
      return {Errc::out_of_range,
              fmt::format("{}: value {} {} is not one of {} {}", spec.name, value, spec.unit,
                          fmt::join(spec.allowed, ", "), spec.unit)};
    return {};
  }
  if (value < spec.min || value > spec.max)
    return {Errc::out_of_range,
            fmt::format("{}: value {} {} is outside the allowed range [{}, {}] {}", spec.name,
                        value, spec.unit, spec.min, spec.max, spec.unit)};
  return {};
}

}  // namespace semservo::hw
