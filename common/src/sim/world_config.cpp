#include <fmt/format.h>
#include <toml++/toml.h>

#include <cmath>
#include <cstdint>
#include <fstream>
#include <set>
#include <sstream>
#include <stdexcept>

#include "semservo/sim/world.hpp"

namespace semservo::sim {
namespace {

using core::Errc;
using core::Error;

Error bad(const std::string& what) { return Error(Errc::invalid_argument, what); }

core::Result<std::string> read_file(const std::string& path) {
  std::ifstream in(path);
  if (!in) return Error(Errc::not_found, fmt::format("cannot open '{}'", path));
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Reads `key` from `t` into `out` if present; wrong types are errors naming the key.
template <class T>
core::Status get(const toml::table& t, const char* key, T& out, const std::string& ctx) {
  const toml::node* n = t.get(key);
  if (!n) return {};
  if constexpr (std::is_same_v<T, bool>) {
    if (auto v = n->value<bool>()) {
      out = *v;
      return {};
    }
  } else if constexpr (std::is_same_v<T, std::string>) {
    if (auto v = n->value<std::string>()) {
      out = *v;
      return {};
    }
  } else if constexpr (std::is_integral_v<T>) {
    if (auto v = n->value<std::int64_t>()) {
      if (*v < 0 && std::is_unsigned_v<T>)
        return bad(fmt::format("{}{}: value {} must not be negative", ctx, key, *v));
      out = static_cast<T>(*v);
      return {};
    }
  } else {
    if (auto v = n->value<double>()) {
      out = *v;
      return {};
    }
  }
  return bad(fmt::format("{}{}: value has the wrong type", ctx, key));
}

core::Status check_keys(const toml::table& t, const std::set<std::string>& allowed,
                        const std::string& ctx) {
  for (const auto& [k, v] : t) {
    if (!allowed.count(std::string(k.str())))
      return bad(fmt::format("{}unknown key '{}'", ctx, k.str()));
  }
  return {};
}

#define SEMSERVO_TRY(expr) \
  if (auto st_ = (expr)) return st_

core::Status parse_faults(const toml::table& t, FaultPlan& f, const std::string& ctx) {
  SEMSERVO_TRY(check_keys(
      t, {"drop_connection_after_frames", "freeze", "ramp", "stage_noop", "vibration"}, ctx));
  if (t.get("drop_connection_after_frames")) {
    std::uint64_t n = 0;
    SEMSERVO_TRY(get(t, "drop_connection_after_frames", n, ctx));
    f.drop_connection_after_frames = n;
  }
  auto each = [&](const char* key, auto&& fn) -> core::Status {
    const toml::node* n = t.get(key);
    if (!n) return {};
    const toml::array* arr = n->as_array();
    if (!arr) return bad(fmt::format("{}{}: expected an array of tables ([[{}]])", ctx, key, key));
    for (const auto& e : *arr) {
      const toml::table* et = e.as_table();
      if (!et) return bad(fmt::format("{}{}: expected tables", ctx, key));
      SEMSERVO_TRY(fn(*et, ctx + key + "."));
    }
    return {};
  };
  SEMSERVO_TRY(each("freeze", [&](const toml::table& e, const std::string& c) -> core::Status {
    SEMSERVO_TRY(check_keys(e, {"from_frame", "count"}, c));
    FaultPlan::Freeze fr;
    SEMSERVO_TRY(get(e, "from_frame", fr.from_frame, c));
    SEMSERVO_TRY(get(e, "count", fr.count, c));
    f.freezes.push_back(fr);
    return {};
  }));
  SEMSERVO_TRY(each("ramp", [&](const toml::table& e, const std::string& c) -> core::Status {
    SEMSERVO_TRY(check_keys(e, {"param", "start_s", "duration_s", "delta"}, c));
    FaultPlan::Ramp r;
    SEMSERVO_TRY(get(e, "param", r.param, c));
    SEMSERVO_TRY(get(e, "start_s", r.start_s, c));
    SEMSERVO_TRY(get(e, "duration_s", r.duration_s, c));
    SEMSERVO_TRY(get(e, "delta", r.delta, c));
    if (r.param != "brightness" && r.param != "contrast")
      return bad(fmt::format("{}param: value '{}' is not one of brightness, contrast", c, r.param));
    if (r.duration_s < 0)
      return bad(fmt::format("{}duration_s: value {} must be >= 0", c, r.duration_s));
    f.ramps.push_back(r);
    return {};
  }));
  SEMSERVO_TRY(each("stage_noop", [&](const toml::table& e, const std::string& c) -> core::Status {
    SEMSERVO_TRY(check_keys(e, {"start_s", "end_s"}, c));
    FaultPlan::Window w;
    SEMSERVO_TRY(get(e, "start_s", w.start_s, c));
    SEMSERVO_TRY(get(e, "end_s", w.end_s, c));
    if (w.end_s < w.start_s)
      return bad(fmt::format("{}end_s: value {} is before start_s {}", c, w.end_s, w.start_s));
    f.stage_noop.push_back(w);
    return {};
  }));
  SEMSERVO_TRY(each("vibration", [&](const toml::table& e, const std::string& c) -> core::Status {
    SEMSERVO_TRY(check_keys(e, {"start_s", "duration_s", "amplitude_nm", "frequency_hz"}, c));
    Vibration v;
    SEMSERVO_TRY(get(e, "start_s", v.start_s, c));
    SEMSERVO_TRY(get(e, "duration_s", v.duration_s, c));
    SEMSERVO_TRY(get(e, "amplitude_nm", v.amplitude_nm, c));
    SEMSERVO_TRY(get(e, "frequency_hz", v.frequency_hz, c));
    if (v.frequency_hz <= 0)
      return bad(fmt::format("{}frequency_hz: value {} must be > 0", c, v.frequency_hz));
    f.vibrations.push_back(v);
    return {};
  }));
  return {};
}

// `[artefacts]`: `preset = "..."` first, then any field overriding it.
core::Status parse_artefacts(const toml::table& t, ScanArtefacts& a, const std::string& ctx) {
  SEMSERVO_TRY(
      check_keys(t,
                 {"preset", "line_offset_sd", "line_gain_sd", "jitter_px_rms", "hum_amplitude",
                  "hum_hz", "hum_phase_rad", "hum_line_locked", "bandwidth_hz"},
                 ctx));
  if (t.get("preset")) {
    std::string name;
    SEMSERVO_TRY(get(t, "preset", name, ctx));
    try {
      a = ScanArtefacts::preset(name);
    } catch (const std::exception& e) {
      return bad(ctx + "preset: " + e.what());
    }
  }
  SEMSERVO_TRY(get(t, "line_offset_sd", a.line_offset_sd, ctx));
  SEMSERVO_TRY(get(t, "line_gain_sd", a.line_gain_sd, ctx));
  SEMSERVO_TRY(get(t, "jitter_px_rms", a.jitter_px_rms, ctx));
  SEMSERVO_TRY(get(t, "hum_amplitude", a.hum_amplitude, ctx));
  SEMSERVO_TRY(get(t, "hum_hz", a.hum_hz, ctx));
  SEMSERVO_TRY(get(t, "hum_phase_rad", a.hum_phase_rad, ctx));
  SEMSERVO_TRY(get(t, "hum_line_locked", a.hum_line_locked, ctx));
  SEMSERVO_TRY(get(t, "bandwidth_hz", a.bandwidth_hz, ctx));
  return {};
}

/// `[stage]`: the piezo stage's keys.
core::Status parse_stage(const toml::table& st, PiezoStageConfig& stage, const std::string& sc) {
  SEMSERVO_TRY(check_keys(
      st, {"travel_um", "loop_width", "skew", "creep_gamma", "settle_ms", "initial_v"}, sc));
  SEMSERVO_TRY(get(st, "travel_um", stage.travel_um, sc));
  SEMSERVO_TRY(get(st, "creep_gamma", stage.creep_gamma, sc));
  SEMSERVO_TRY(get(st, "settle_ms", stage.settle_ms, sc));
  SEMSERVO_TRY(get(st, "initial_v", stage.initial_v, sc));
  for (const char* key : {"loop_width", "skew"}) {
    const toml::node* an = st.get(key);
    if (!an) continue;
    const toml::array* a = an->as_array();
    if (!a || a->size() != 3)
      return bad(fmt::format("{}{}: expected an array of 3 numbers", sc, key));
    auto& dst = std::string(key) == "skew" ? stage.skew : stage.loop_width;
    for (std::size_t i = 0; i < 3; ++i) {
      auto v = (*a)[i].value<double>();
      if (!v) return bad(fmt::format("{}{}[{}]: expected a number", sc, key, i));
      dst[i] = *v;
    }
  }
  return {};
}

// `[handling]`: the keys of HandlingConfig.
core::Status parse_handling(const toml::table& t, HandlingConfig& h, const std::string& ctx) {
  SEMSERVO_TRY(check_keys(
      t,
      {"part_count", "part_size_um", "part_thickness_um", "part_max_rotation_deg",
       "finger_gap_max_um", "finger_width_um", "finger_thickness_um", "finger_stiffness_un_per_um",
       "sensor_noise_un", "hold_force_un", "adhesion_probability", "adhesion_force_un",
       "collision_force_un", "substrate_stiffness_un_per_um", "gripper_start_height_um"},
      ctx));
  SEMSERVO_TRY(get(t, "part_count", h.part_count, ctx));
  SEMSERVO_TRY(get(t, "part_size_um", h.part_size_um, ctx));
  SEMSERVO_TRY(get(t, "part_thickness_um", h.part_thickness_um, ctx));
  SEMSERVO_TRY(get(t, "part_max_rotation_deg", h.part_max_rotation_deg, ctx));
  SEMSERVO_TRY(get(t, "finger_gap_max_um", h.finger_gap_max_um, ctx));
  SEMSERVO_TRY(get(t, "finger_width_um", h.finger_width_um, ctx));
  SEMSERVO_TRY(get(t, "finger_thickness_um", h.finger_thickness_um, ctx));
  SEMSERVO_TRY(get(t, "finger_stiffness_un_per_um", h.finger_stiffness_un_per_um, ctx));
  SEMSERVO_TRY(get(t, "sensor_noise_un", h.sensor_noise_un, ctx));
  SEMSERVO_TRY(get(t, "hold_force_un", h.hold_force_un, ctx));
  SEMSERVO_TRY(get(t, "adhesion_probability", h.adhesion_probability, ctx));
  SEMSERVO_TRY(get(t, "adhesion_force_un", h.adhesion_force_un, ctx));
  SEMSERVO_TRY(get(t, "collision_force_un", h.collision_force_un, ctx));
  SEMSERVO_TRY(get(t, "substrate_stiffness_un_per_um", h.substrate_stiffness_un_per_um, ctx));
  SEMSERVO_TRY(get(t, "gripper_start_height_um", h.gripper_start_height_um, ctx));
  return {};
}

}  // namespace

ScanArtefacts ScanArtefacts::preset(const std::string& name) {
  ScanArtefacts a;
  if (name == "none") return a;
  if (name == "fast_scan_real_detector") {
    // Chosen for the default operating point (gold on carbon, 360 ns dwell, 512 x 512):
    // docs/simulator.md, "Scan artefacts", gives the figures they produce.
    a.line_offset_sd = 0.09;
    a.line_gain_sd = 0.06;
    a.jitter_px_rms = 0.3;
    a.hum_amplitude = 0.05;
    a.hum_hz = 50;
    a.hum_phase_rad = 0;
    a.hum_line_locked = false;
    a.bandwidth_hz = 850e3;
    return a;
  }
  throw std::invalid_argument(
      fmt::format("unknown artefacts preset '{}' (one of none, fast_scan_real_detector)", name));
}

core::Result<FaultPlan> FaultPlan::from_toml_string(std::string_view text) {
  toml::table t;
  try {
    t = toml::parse(text);
  } catch (const toml::parse_error& e) {
    return bad(fmt::format("fault plan: TOML error at line {}: {}", e.source().begin.line,
                           e.description()));
  }
  FaultPlan f;
  if (auto st = parse_faults(t, f, "fault plan: ")) return st;
  return f;
}

core::Result<FaultPlan> FaultPlan::from_toml_file(const std::string& path) {
  auto text = read_file(path);
  if (!text) return text.error();
  auto r = from_toml_string(*text);
  if (!r) return Error(r.error().code, path + ": " + r.error().message());
  return r;
}

namespace {
/// The astigmatism keys: the preset first (`astigmatism`), then the explicit keys over it.
core::Status parse_astigmatism(const toml::table& t, WorldConfig& c, const std::string& ctx) {
  if (t.get("astigmatism")) {
    std::string preset;
    SEMSERVO_TRY(get(t, "astigmatism", preset, ctx));
    try {
      c.apply_astigmatism_preset(preset);
    } catch (const std::exception& e) {
      return bad(ctx + e.what());
    }
  }
  SEMSERVO_TRY(get(t, "astig_x_um", c.astig_x_um, ctx));
  SEMSERVO_TRY(get(t, "astig_y_um", c.astig_y_um, ctx));
  SEMSERVO_TRY(get(t, "stigmator_um_per_pct", c.stigmator_um_per_pct, ctx));
  SEMSERVO_TRY(get(t, "astig_um", c.astig_um, ctx));
  SEMSERVO_TRY(get(t, "astig_angle_deg", c.astig_angle_deg, ctx));
  SEMSERVO_TRY(get(t, "astig_drift_deg_per_h", c.astig_drift_deg_per_h, ctx));
  SEMSERVO_TRY(get(t, "astig_growth_per_h", c.astig_growth_per_h, ctx));
  SEMSERVO_TRY(get(t, "astig_wd_exponent", c.astig_wd_exponent, ctx));
  SEMSERVO_TRY(get(t, "astig_kv_exponent", c.astig_kv_exponent, ctx));
  return {};
}
}  // namespace

core::Result<WorldConfig> WorldConfig::from_toml_string(std::string_view text) {
  toml::table doc;
  try {
    doc = toml::parse(text);
  } catch (const toml::parse_error& e) {
    return bad(fmt::format("sim config: TOML error at line {}: {}", e.source().begin.line,
                           e.description()));
  }
  // Either a whole file of sim keys or a [sim] table inside a larger server config.
  const toml::table* tp = &doc;
  if (const toml::node* n = doc.get("sim"); n && n->as_table()) tp = n->as_table();
  const toml::table& t = *tp;
  const std::string ctx = "sim config: ";
  WorldConfig c;
  SEMSERVO_TRY(check_keys(t,
                          {"specimen",
                           "seed",
                           "real_time",
                           "drift",
                           "gun",
                           "filament_on_s",
                           "specimen_wd_mm",
                           "stage_rotation_deg",
                           "collection_efficiency",
                           "detector_noise",
                           "shot_noise",
                           "bit_depth",
                           "pixel_dead_ns",
                           "line_dead_ns",
                           "lens_hysteresis_steps",
                           "rotation_ref_deg",
                           "astig_x_um",
                           "astig_y_um",
                           "stigmator_um_per_pct",
                           "astigmatism",
                           "astig_um",
                           "astig_angle_deg",
                           "astig_drift_deg_per_h",
                           "astig_growth_per_h",
                           "astig_wd_exponent",
                           "astig_kv_exponent",
                           "dark_defocus_um",
                           "focus_curve_z0_mm",
                           "gripper_height_mm",
                           "magnification",
                           "charging_tau_s",
                           "stage",
                           "faults",
                           "fault_plan",
                           "artefacts",
                           "handling"},
                          ctx));
  SEMSERVO_TRY(get(t, "specimen", c.specimen, ctx));
  SEMSERVO_TRY(get(t, "seed", c.seed, ctx));
  SEMSERVO_TRY(get(t, "real_time", c.real_time, ctx));
  SEMSERVO_TRY(get(t, "drift", c.drift, ctx));
  SEMSERVO_TRY(get(t, "gun", c.gun, ctx));
  SEMSERVO_TRY(get(t, "filament_on_s", c.filament_on_s, ctx));
  SEMSERVO_TRY(get(t, "specimen_wd_mm", c.specimen_wd_mm, ctx));
  SEMSERVO_TRY(get(t, "stage_rotation_deg", c.stage_rotation_deg, ctx));
  SEMSERVO_TRY(get(t, "collection_efficiency", c.collection_efficiency, ctx));
  SEMSERVO_TRY(get(t, "detector_noise", c.detector_noise, ctx));
  SEMSERVO_TRY(get(t, "shot_noise", c.shot_noise, ctx));
  SEMSERVO_TRY(get(t, "bit_depth", c.bit_depth, ctx));
  SEMSERVO_TRY(get(t, "pixel_dead_ns", c.pixel_dead_ns, ctx));
  SEMSERVO_TRY(get(t, "line_dead_ns", c.line_dead_ns, ctx));
  SEMSERVO_TRY(get(t, "lens_hysteresis_steps", c.lens_hysteresis_steps, ctx));
  SEMSERVO_TRY(get(t, "rotation_ref_deg", c.rotation_ref_deg, ctx));
  SEMSERVO_TRY(parse_astigmatism(t, c, ctx));
  SEMSERVO_TRY(get(t, "dark_defocus_um", c.dark_defocus_um, ctx));
  SEMSERVO_TRY(get(t, "focus_curve_z0_mm", c.focus_curve_z0_mm, ctx));
  SEMSERVO_TRY(get(t, "gripper_height_mm", c.gripper_height_mm, ctx));
  SEMSERVO_TRY(get(t, "magnification", c.magnification, ctx));
  SEMSERVO_TRY(get(t, "charging_tau_s", c.charging_tau_s, ctx));
  if (const toml::node* n = t.get("stage")) {
    const toml::table* st = n->as_table();
    if (!st) return bad(ctx + "stage: expected a table");
    SEMSERVO_TRY(parse_stage(*st, c.stage, ctx + "stage."));
  }
  if (const toml::node* n = t.get("faults")) {
    const toml::table* ft = n->as_table();
    if (!ft) return bad(ctx + "faults: expected a table");
    SEMSERVO_TRY(parse_faults(*ft, c.faults, ctx + "faults."));
  }
  if (const toml::node* n = t.get("artefacts")) {
    const toml::table* at = n->as_table();
    if (!at) return bad(ctx + "artefacts: expected a table");
    SEMSERVO_TRY(parse_artefacts(*at, c.artefacts, ctx + "artefacts."));
  }
  if (const toml::node* n = t.get("handling")) {
    const toml::table* ht = n->as_table();
    if (!ht) return bad(ctx + "handling: expected a table");
    SEMSERVO_TRY(parse_handling(*ht, c.handling, ctx + "handling."));
  }
  if (t.get("fault_plan")) {
    std::string path;
    SEMSERVO_TRY(get(t, "fault_plan", path, ctx));
    auto f = FaultPlan::from_toml_file(path);
    if (!f) return f.error();
    c.faults = *f;
  }
  if (auto st = c.validate()) return st;
  return c;
}

core::Result<WorldConfig> WorldConfig::from_toml_file(const std::string& path) {
  auto text = read_file(path);
  if (!text) return text.error();
  auto r = from_toml_string(*text);
  if (!r) return Error(r.error().code, path + ": " + r.error().message());
  return r;
}

core::Result<WorldConfig> WorldConfig::from_section_of_file(const std::string& path,
                                                            const std::string& section) {
  auto text = read_file(path);
  if (!text) return text.error();
  toml::table doc;
  try {
    doc = toml::parse(*text);
  } catch (const toml::parse_error& e) {
    return bad(
        fmt::format("{}: TOML error at line {}: {}", path, e.source().begin.line, e.description()));
  }
  const toml::node* n = doc.get(section);
  if (!n) return WorldConfig{};
  if (!n->as_table()) return bad(fmt::format("{}: [{}] must be a table", path, section));
  toml::table wrapped;
  wrapped.insert("sim", *n->as_table());
  std::ostringstream os;
  os << wrapped;
  auto r = from_toml_string(os.str());
  if (!r) return Error(r.error().code, path + ": " + r.error().message());
  return r;
}

core::Status WorldConfig::validate() const {
  try {
    (void)specimen_from_name(specimen);
    (void)DriftConfig::preset(drift);
  } catch (const std::exception& e) {
    return bad(e.what());
  }
  if (gun != "tungsten" && gun != "feg")
    return bad(fmt::format("gun: value '{}' is not one of tungsten, feg", gun));
  if (bit_depth != 8 && bit_depth != 16)
    return bad(fmt::format("bit_depth: value {} is not one of 8, 16", bit_depth));
  auto range = [](const char* name, double v, double lo, double hi) -> core::Status {
    if (!(v >= lo && v <= hi))
      return Error(Errc::out_of_range,
                   fmt::format("{}: value {} is outside [{}, {}]", name, v, lo, hi));
    return {};
  };
  SEMSERVO_TRY(range("specimen_wd_mm", specimen_wd_mm, 1, 50));
  SEMSERVO_TRY(range("stage_rotation_deg", stage_rotation_deg, -45, 45));
  SEMSERVO_TRY(range("collection_efficiency", collection_efficiency, 1e-4, 1));
  SEMSERVO_TRY(range("detector_noise", detector_noise, 0, 10));
  SEMSERVO_TRY(range("pixel_dead_ns", pixel_dead_ns, 0, 1e6));
  SEMSERVO_TRY(range("line_dead_ns", line_dead_ns, 0, 1e9));
  SEMSERVO_TRY(range("lens_hysteresis_steps", lens_hysteresis_steps, 0, 50));
  SEMSERVO_TRY(range("focus_curve_z0_mm", focus_curve_z0_mm, 0.01, 1000));
  SEMSERVO_TRY(range("dark_defocus_um", dark_defocus_um, 1e-3, 1e6));
  SEMSERVO_TRY(range("gripper_height_mm", gripper_height_mm, 0, 40));
  SEMSERVO_TRY(range("charging_tau_s", charging_tau_s, 1e-3, 1e6));
  SEMSERVO_TRY(range("stigmator_um_per_pct", stigmator_um_per_pct, 0, 1e3));
  SEMSERVO_TRY(range("astig_x_um", astig_x_um, -1e4, 1e4));
  SEMSERVO_TRY(range("astig_y_um", astig_y_um, -1e4, 1e4));
  SEMSERVO_TRY(range("astig_um", astig_um, 0, 1e4));
  SEMSERVO_TRY(range("astig_angle_deg", astig_angle_deg, -360, 360));
  SEMSERVO_TRY(range("astig_drift_deg_per_h", astig_drift_deg_per_h, -3600, 3600));
  SEMSERVO_TRY(range("astig_growth_per_h", astig_growth_per_h, -1, 100));
  SEMSERVO_TRY(range("astig_wd_exponent", astig_wd_exponent, -4, 4));
  SEMSERVO_TRY(range("astig_kv_exponent", astig_kv_exponent, -4, 4));
  if (magnification != 0) SEMSERVO_TRY(range("magnification", magnification, 10, 1e6));
  SEMSERVO_TRY(range("stage.travel_um", stage.travel_um, 1, 1e4));
  SEMSERVO_TRY(range("stage.creep_gamma", stage.creep_gamma, 0, 0.1));
  SEMSERVO_TRY(range("stage.settle_ms", stage.settle_ms, 0, 1e4));
  SEMSERVO_TRY(range("stage.initial_v", stage.initial_v, stage.u_min_v, stage.u_max_v));
  SEMSERVO_TRY(range("artefacts.line_offset_sd", artefacts.line_offset_sd, 0, 1));
  SEMSERVO_TRY(range("artefacts.line_gain_sd", artefacts.line_gain_sd, 0, 0.5));
  SEMSERVO_TRY(range("artefacts.jitter_px_rms", artefacts.jitter_px_rms, 0, 10));
  SEMSERVO_TRY(range("artefacts.hum_amplitude", artefacts.hum_amplitude, 0, 1));
  SEMSERVO_TRY(range("artefacts.hum_hz", artefacts.hum_hz, 0.01, 1e6));
  SEMSERVO_TRY(range("artefacts.hum_phase_rad", artefacts.hum_phase_rad, -2 * M_PI, 2 * M_PI));
  if (artefacts.bandwidth_hz != 0)
    SEMSERVO_TRY(range("artefacts.bandwidth_hz", artefacts.bandwidth_hz, 1, 1e12));
  const HandlingConfig& h = handling;
  SEMSERVO_TRY(range("handling.part_count", h.part_count, 0, 20));
  SEMSERVO_TRY(range("handling.part_size_um", h.part_size_um, 0.5, 100));
  SEMSERVO_TRY(range("handling.part_thickness_um", h.part_thickness_um, 0.1, 100));
  SEMSERVO_TRY(range("handling.part_max_rotation_deg", h.part_max_rotation_deg, 0, 45));
  SEMSERVO_TRY(range("handling.finger_gap_max_um", h.finger_gap_max_um, 1, 200));
  SEMSERVO_TRY(range("handling.finger_width_um", h.finger_width_um, 1, 200));
  SEMSERVO_TRY(range("handling.finger_thickness_um", h.finger_thickness_um, 0.1, 200));
  SEMSERVO_TRY(
      range("handling.finger_stiffness_un_per_um", h.finger_stiffness_un_per_um, 1e-3, 1e3));
  SEMSERVO_TRY(range("handling.sensor_noise_un", h.sensor_noise_un, 0, 10));
  SEMSERVO_TRY(range("handling.hold_force_un", h.hold_force_un, 0, 1e3));
  SEMSERVO_TRY(range("handling.adhesion_probability", h.adhesion_probability, 0, 1));
  SEMSERVO_TRY(range("handling.adhesion_force_un", h.adhesion_force_un, 0, 1e3));
  SEMSERVO_TRY(range("handling.collision_force_un", h.collision_force_un, 0, 1e4));
  SEMSERVO_TRY(
      range("handling.substrate_stiffness_un_per_um", h.substrate_stiffness_un_per_um, 1e-3, 1e4));
  SEMSERVO_TRY(range("handling.gripper_start_height_um", h.gripper_start_height_um, 0, 5000));
  if (h.part_size_um >= h.finger_gap_max_um)
    return bad(fmt::format("handling.part_size_um: value {} does not fit the open gap {} um",
                           h.part_size_um, h.finger_gap_max_um));
  for (int i = 0; i < 3; ++i) {
    SEMSERVO_TRY(range("stage.loop_width", stage.loop_width[i], 0.005, 0.4));
    SEMSERVO_TRY(range("stage.skew", stage.skew[i], -0.5, 0.5));
  }
  return {};
}

}  // namespace semservo::sim
