#include <stdexcept>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "semservo/hw/comedi_daq.hpp"
#include "semservo/hw/remcon_column.hpp"
#include "semservo/image_server/backend.hpp"
#include "semservo/image_server/external_scan_controller.hpp"
#include "semservo/sim/sim_daq.hpp"
#include "semservo/sim/sim_scan_controller.hpp"

namespace semservo::image_server {

namespace {
// The simulated SEM: world settings from the [sim] table of the daemon's TOML; seed, pacing and
// bit depth from the server options (command line / [image_server]).
std::shared_ptr<sim::World> make_world(const BackendOptions& o) {
  sim::WorldConfig cfg;
  if (!o.config_file.empty()) {
    auto r = sim::WorldConfig::from_section_of_file(o.config_file);
    if (!r) throw std::invalid_argument(r.error().message());
    cfg = *r;
  }
  cfg.seed = o.seed;
  cfg.real_time = o.real_time;
  cfg.bit_depth = o.bit_depth;
  auto world = sim::World::create(cfg);
  if (!world) throw std::invalid_argument(world.error().message());
  return *world;
}

/// The truth queries and fault flags of a backend whose frames come from `w`.
void attach_world(Backend& b, const std::shared_ptr<sim::World>& w) {
  b.truth_json = [w](const std::vector<double>& drift_at_s) { return w->truth_json(drift_at_s); };
  b.true_height_map_um = [w] { return w->true_height_map_um(); };
  b.connection_should_drop = [w] { return w->connection_should_drop(); };
  b.world = w;
}

Backend make_sim_backend(const BackendOptions& o) {
  auto w = make_world(o);
  Backend b;
  b.scan = std::make_unique<sim::SimScanController>(w);
  b.interrupt = [w] { w->interrupt(); };
  attach_world(b, w);
  return b;
}

/// [external_scan] as the controller takes it (wiring, limits, timing, calibration file).
ExternalScanOptions external_scan_options(const config::Config::ExternalScan& x) {
  ExternalScanOptions eo;
  eo.stream.ao_channels = {static_cast<int>(x.ao_x_channel), static_cast<int>(x.ao_y_channel)};
  eo.stream.ai_channels = {static_cast<int>(x.ai_se_channel)};
  eo.stream.ao_range = {x.ao_min_v, x.ao_max_v};
  eo.stream.ai_range = {x.ai_min_v, x.ai_max_v};
  eo.safe = {scan::SafeRange{x.safe_min_v, x.safe_max_v},
             scan::SafeRange{x.safe_min_v, x.safe_max_v}};
  if (!x.calibration_file.empty()) {
    auto cal = scan::FieldCalibration::from_toml_file(x.calibration_file);
    if (!cal)
      throw std::invalid_argument(
          fmt::format("[external_scan] calibration_file: {}", cal.error().message()));
    eo.field = *cal;
  }
  eo.field_width_um_at_mag1 = x.field_width_um_at_mag1;
  eo.settle_ns = x.settle_us * 1e3;
  eo.frame_settle_ns = x.frame_settle_us * 1e3;
  eo.settle_run_up = x.settle_run_up;
  eo.oversampling = static_cast<int>(x.oversampling);
  eo.serpentine = x.serpentine;
  eo.video_min_v = x.video_min_v;
  eo.video_max_v = x.video_max_v;
  eo.focus_curve_z0_mm = x.focus_curve_z0_mm;
  eo.io_timeout = std::chrono::milliseconds(x.io_timeout_ms);
  return eo;
}

std::unique_ptr<hw::Column> make_column(const std::string& spec) {
  if (spec == "none" || spec.empty()) return nullptr;
  auto c = hw::make_remcon_column(spec);
  if (!c) throw std::invalid_argument(fmt::format("--column: {}", c.error().message()));
  return std::move(c).value();
}

// semservo's own scan: a DAQ plays the waveform, a column driver sets the microscope. With
// `--daq sim` the DAQ samples a simulated World (truth and hosted fakes act on it).
Backend make_external_scan_backend(const BackendOptions& o) {
  const auto& x = o.external_scan;
  ExternalScanOptions eo = external_scan_options(x);
  Backend b;
  std::unique_ptr<hw::StreamingDaq> daq;
  if (x.daq == "sim") {
    auto w = make_world(o);
    daq = std::make_unique<sim::SimDaq>(w);
    eo.now_ns = [w] { return w->now_ns(); };
    eo.focus_curve_z0_mm = w->config().focus_curve_z0_mm;  // the simulated lens
    eo.stage_um = [w] {
      const auto& st = w->config().stage;
      const double um_per_v = st.travel_um / (st.u_max_v - st.u_min_v);
      return core::StagePositionUm{(w->stage_voltage_v(0) - st.u_min_v) * um_per_v,
                                   (w->stage_voltage_v(1) - st.u_min_v) * um_per_v,
                                   (w->stage_voltage_v(2) - st.u_min_v) * um_per_v};
    };
    // The World's truth (pixel size, drift in pixels, height map) speaks of the scanned field.
    eo.on_scan_setting = [w](std::string_view name, double v) {
      if (auto st = w->set_param(name, v))
        spdlog::debug("external-scan: the simulator's truth keeps {}: {}", name, st.message());
    };
    attach_world(b, w);
  } else if (x.daq.rfind("comedi:", 0) == 0) {
    daq = hw::make_comedi_daq(x.daq.substr(7));
  } else {
    throw std::invalid_argument(fmt::format(
        "--daq '{}': choose sim or comedi:/dev/comediN (the comedi device file)", x.daq));
  }
  auto ctl = std::make_unique<ExternalScanController>(std::move(daq), make_column(x.column),
                                                      std::move(eo));
  if (auto st = ctl->open_daq()) throw std::runtime_error(st.message());
  // The Backend owns the controller for as long as its hooks can run.
  ExternalScanController* raw = ctl.get();
  // The column connects once the server starts (after --fake-devices put its fake in place);
  // until it answers, scans fail with its reason and retry.
  b.on_start = [raw] {
    if (auto st = raw->connect_column()) spdlog::error("{}", st.message());
  };
  b.interrupt = [raw] { raw->interrupt(); };
  b.scan = std::move(ctl);
  return b;
}
}  // namespace

Backend make_backend(const BackendOptions& opts) {
  if (opts.kind == "sim") return make_sim_backend(opts);
  if (opts.kind == "synthetic") return make_synthetic_backend(opts);
  if (opts.kind == "external-scan") return make_external_scan_backend(opts);
  throw std::invalid_argument("unknown backend '" + opts.kind +
                              "' (choose synthetic, sim or external-scan)");
}

}  // namespace semservo::image_server
