#include <stdexcept>

#include "semservo/image_server/backend.hpp"
#include "semservo/sim/sim_scan_controller.hpp"

namespace semservo::image_server {

namespace {
// The simulated SEM: world settings from the [sim] table of the daemon's TOML; seed, pacing and
// bit depth from the server options (command line / [image_server]).
Backend make_sim_backend(const BackendOptions& o) {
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
  std::shared_ptr<sim::World> w = *world;
  Backend b;
  b.scan = std::make_unique<sim::SimScanController>(w);
  b.truth_json = [w](const std::vector<double>& drift_at_s) { return w->truth_json(drift_at_s); };
  b.true_height_map_um = [w] { return w->true_height_map_um(); };
  b.interrupt = [w] { w->interrupt(); };
  b.connection_should_drop = [w] { return w->connection_should_drop(); };
  b.world = w;
  return b;
}
}  // namespace

Backend make_backend(const BackendOptions& opts) {
  if (opts.kind == "sim") return make_sim_backend(opts);
  if (opts.kind == "synthetic") return make_synthetic_backend(opts);
  throw std::invalid_argument("unknown backend '" + opts.kind + "' (choose synthetic or sim)");
}

}  // namespace semservo::image_server
