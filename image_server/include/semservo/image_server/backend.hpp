#pragma once
/// Scan backends of the image server: what produces frames. `--backend synthetic|sim|external-scan`
/// picks one through make_backend() (src/backend_factory.cpp).
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/config/config.hpp"
#include "semservo/hw/scan_controller.hpp"

namespace semservo::sim {
class World;
}

namespace semservo::image_server {

struct BackendOptions {
  /// "sim" (default, simulated SEM with truth), "synthetic" or "external-scan" (a DAQ plays
  /// semservo's own scan, a column driver sets the microscope: `external_scan`)
  std::string kind = "sim";
  bool real_time = true;    ///< pace scans by dwell x pixels; false: virtual time, no sleeping
  int bit_depth = 8;        ///< frame depth, 8 or 16
  std::uint64_t seed = 1;   ///< noise seed (deterministic runs)
  std::string config_file;  ///< the daemon's TOML file, for backends with their own tables
  config::Config::ExternalScan external_scan;  ///< [external_scan], --daq, --column
};

/// A constructed backend. `truth_json` and `true_height_map_um` are empty unless the backend is
/// a simulator with ground truth (truth_json's argument: frame times to report the true drift at);
/// `on_start` runs once before the first acquisition; `interrupt` (optional) wakes an acquire()
/// that is waiting out a long scan so shutdown is prompt.
struct Backend {
  std::unique_ptr<hw::ScanController> scan;
  std::function<std::string(const std::vector<double>& drift_at_s)> truth_json;
  std::function<cv::Mat()> true_height_map_um;  ///< CV_32F, um, one value per pixel of the scan
  std::function<void()> on_start;
  std::function<void()> interrupt;
  /// Fault injection (sim backend, `[sim.faults] drop_connection_after_frames`): true once the
  /// server should drop its client connections. Empty for backends without a fault plan.
  std::function<bool()> connection_should_drop;
  /// The simulated World behind a sim backend (null otherwise), for devices hosted in the
  /// server that must act on the same specimen the frames show (fake_devices_host.hpp).
  std::shared_ptr<sim::World> world;
};

/// Builds the backend named by opts.kind; throws std::invalid_argument naming an unknown kind.
Backend make_backend(const BackendOptions& opts);

/// The built-in synthetic backend (textured specimen, focus blur, shot noise).
Backend make_synthetic_backend(const BackendOptions& opts);

}  // namespace semservo::image_server
