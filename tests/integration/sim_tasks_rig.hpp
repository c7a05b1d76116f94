#pragma once
// Both daemons in-process on ephemeral ports with authentication on: an image server on the
// simulator with a virtual clock (configurable [sim] table and frame size) and a control server
// without devices. Only the tests read the simulator's truth (through the World or the image
// server's truth query).
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <thread>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/sim_scan_controller.hpp"

namespace semservo::test {

namespace fs = std::filesystem;

struct SimRigOptions {
  int size_px = 256;
  double dwell_ns = 2000;
  std::string sim_table;                 ///< lines of the [sim] table
  std::map<std::string, double> params;  ///< extra initial SEM parameters
  std::uint64_t seed = 1;                ///< the simulator's seed (the image server's backend)
};

class SimTasksRig {
 public:
  fs::path dir;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t image_port = 0, control_port = 0;

  explicit SimTasksRig(const SimRigOptions& so) {
    dir = make_rig_dir("sim");
    write_rig_keys(dir, {{"ops", auth::Role::operator_}, {"link", auth::Role::operator_}});
    const fs::path config = dir / "semservo.toml";
    std::ofstream(config) << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
                          << "[runs]\ndir = \"runs\"\n"
                          << "[sim]\n"
                          << so.sim_table << "\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());

    image_server::ImageServerOptions io;
    io.initial_params = {{"width", so.size_px}, {"height", so.size_px}, {"dwell_ns", so.dwell_ns}};
    for (const auto& [k, v] : so.params) io.initial_params[k] = v;
    io.backend.kind = "sim";
    io.backend.real_time = false;
    io.backend.seed = so.seed;
    io.backend.config_file = config.string();
    image = start_rig_image_server(io, *da, image_port);

    control = start_rig_control_server(image_port, *da, config, control_port);
  }

  ~SimTasksRig() { stop_rig(control, image, dir); }

  /// The simulated world (truth for the tests only).
  sim::World& world() {
    auto* s = dynamic_cast<sim::SimScanController*>(&image->scan());
    REQUIRE(s != nullptr);
    return *s->world();
  }

  std::unique_ptr<client::Client> client() { return connect_rig_client(dir, control_port); }
};

/// Sets a SEM parameter through the client; the test fails with the server's reason if refused.
inline void set_sem_param(client::Client& c, const char* name, double v) {
  auto r = c.set_param(name, v);
  INFO(name << " = " << v << ": " << (r.ok() ? "" : r.error().message()));
  REQUIRE(r.ok());
}

/// A SEM parameter's value through the client.
inline double get_sem_param(client::Client& c, const char* name) {
  auto r = c.get_param(name);
  REQUIRE(r.ok());
  const auto& v = r->value();
  return v.kind_case() == v1::Value::kInteger ? double(v.integer()) : v.number();
}

/// Starts `task`, cancels it `after` its start (a few frames into the run) and checks that it
/// ends cancelled within 2 s of the cancel.
inline void check_cancels_promptly(client::TaskClient& tasks, const std::string& task,
                                   const client::TaskParams& params,
                                   std::chrono::milliseconds after) {
  auto started = tasks.start(task, params);
  REQUIRE(started.ok());
  std::this_thread::sleep_for(after);
  REQUIRE_FALSE(tasks.cancel(started->run_id()));
  const auto t0 = std::chrono::steady_clock::now();
  auto r = tasks.wait(started->run_id(), std::chrono::seconds(10));
  REQUIRE(r.ok());
  CHECK(r->state() == v1::TASK_STATE_CANCELLED);
  CHECK(std::chrono::steady_clock::now() - t0 < std::chrono::seconds(2));  // promptly
}

}  // namespace semservo::test
