#pragma once
// The servo tasks' rig: the image server on the simulator (virtual clock) hosting the fake NV 40/3
// on a pseudo-terminal, the control server driving it as its stage, a client through client_lib;
// the simulator's World for the truth. Used by the servo integration and fault tests.
#include <sys/stat.h>

#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <thread>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/fake_devices_host.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::servo_test {

using namespace std::chrono_literals;
namespace pb = semservo::v1;
namespace fs = std::filesystem;

class ServoRig {
 public:
  fs::path dir;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<image_server::FakeDevicesHost> fakes;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t control_port = 0;

  /// `sim_extra`: more lines for the image server's [sim] table (e.g. a [sim.faults] plan);
  /// `seed`: the simulator's seed (noise, specimen).
  explicit ServoRig(const std::string& sim_extra = "", std::uint64_t seed = 7) {
    dir = test::make_rig_dir("servo");
    test::write_rig_keys(dir, {{"ops", auth::Role::operator_}, {"link", auth::Role::operator_}});

    // The image server's config: a 300x field of micro-parts, no drift (accuracy is scored
    // against the stage, and drift would move the target).
    const auto image_cfg = dir / "image.toml";
    std::ofstream(image_cfg)
        << "[sim]\nspecimen = \"microparts\"\ndrift = \"none\"\nmagnification = 300\n"
        << sim_extra << "\n";
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.backend.kind = "sim";
    io.backend.real_time = false;  // virtual clock: frames as fast as they render
    io.backend.config_file = image_cfg.string();
    io.backend.seed = seed;
    io.initial_params = {{"width", 512}, {"height", 512}, {"dwell_ns", 1440}};
    io.shutdown_deadline = std::chrono::milliseconds(500);
    auto be = image_server::make_backend(io.backend);
    world = be.world;
    REQUIRE(world);
    // The operator focuses before servoing (the focus tasks do it on a real session).
    REQUIRE_FALSE(world->set_param("focus_step", std::round(world->truth().best_focus_step)));
    auto host = image_server::FakeDevicesHost::start(world, (dir / "fake").string());
    REQUIRE(host.ok());
    fakes = std::move(host.value());
    REQUIRE(fs::exists(dir / "fake" / "devices.json"));

    const auto config = dir / "semservo.toml";
    std::ofstream(config) << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
                          << "[runs]\ndir = \"runs\"\n"
                          << "[devices]\nstage = \"nv40\"\nstage_port = \"" << fakes->nv40_path()
                          << "\"\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());
    io.authenticator = da->server;
    image = std::make_unique<image_server::ImageServer>(io, std::move(be));
    auto ip = image->start();
    REQUIRE(ip.ok());

    control = test::start_rig_control_server(*ip, *da, config, control_port, 5s);
  }

  ~ServoRig() { test::stop_rig(control, image, dir, fakes); }

  std::unique_ptr<client::Client> client() { return test::connect_rig_client(dir, control_port); }

  std::array<double, 2> truth_um() const {
    const auto t = world->true_stage_um();
    return {t[0], t[1]};
  }
  double pixel_um() const { return world->truth().pixel_size_nm * 1e-3; }
};

/// Runs a task to its end and records every commanded voltage in its progress.
struct Recorder {
  double min_v = 1e9, max_v = -1e9;
  int progress = 0;
  client::TaskClient::ProgressFn fn() {
    return [this](const pb::TaskProgress& p) {
      ++progress;
      for (const char* k : {"x_v", "y_v"}) {
        auto it = p.metrics().find(k);
        if (it == p.metrics().end()) continue;
        min_v = std::min(min_v, it->second);
        max_v = std::max(max_v, it->second);
      }
    };
  }
};

inline pb::TaskResult run_ok(client::TaskClient& tasks, const std::string& name,
                             const client::TaskParams& params, Recorder* rec = nullptr) {
  auto r = tasks.run(name, params, 60s, rec ? rec->fn() : client::TaskClient::ProgressFn{});
  INFO(name << ": " << (r.ok() ? r->status().reason() : r.error().message()));
  REQUIRE(r.ok());
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  return *r;
}

inline double metric(const pb::TaskResult& r, const std::string& k) {
  auto it = r.metrics().find(k);
  return it == r.metrics().end() ? NAN : it->second;
}

}  // namespace semservo::servo_test
