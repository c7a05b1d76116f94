#pragma once
// Both daemons in-process with authentication on, the image server on the simulated World with a
// virtual clock, scanning either with the sim backend or with the external-scan backend
// (`--daq sim --column remcon:DIR/fake/remcon`: the simulated DAQ plays semservo's own waveform
// and the RemCon32 driver sets the column through the fake the server hosts on the same World),
// so a task runs the same way over both and is scored against the same truth.
#include <filesystem>
#include <fstream>
#include <map>
#include <string>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/fake_devices_host.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::test {

struct BackendRigOptions {
  std::string backend = "external-scan";  ///< or "sim"
  int size_px = 256;
  double dwell_ns = 2000;
  std::string sim_table;                 ///< lines of the [sim] table
  std::map<std::string, double> params;  ///< extra initial SEM parameters
  std::uint64_t seed = 1;
  bool stage = false;        ///< the control server drives the hosted NV 40/3 as its stage
  double settle_us = 200;    ///< line settle of the external scan (coil lag 20 us: 10 tau)
  bool focus_first = false;  ///< the lens at the true best focus before the server starts
  bool column = true;        ///< false: --column none
};

class BackendRig {
 public:
  std::filesystem::path dir;
  std::shared_ptr<sim::World> world;
  std::unique_ptr<image_server::FakeDevicesHost> fakes;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t image_port = 0, control_port = 0;

  explicit BackendRig(const BackendRigOptions& o) {
    dir = make_rig_dir(o.backend);
    write_rig_keys(dir, {{"ops", auth::Role::operator_}, {"link", auth::Role::operator_}});
    const auto image_cfg = dir / "image.toml";
    std::ofstream(image_cfg) << "[sim]\n" << o.sim_table << "\n";
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.backend.kind = o.backend;
    io.backend.real_time = false;
    io.backend.seed = o.seed;
    io.backend.config_file = image_cfg.string();
    io.backend.external_scan.daq = "sim";
    io.backend.external_scan.column =
        o.column ? "remcon:" + (dir / "fake" / "remcon").string() : "none";
    io.backend.external_scan.settle_us = o.settle_us;
    io.initial_params = {{"width", o.size_px}, {"height", o.size_px}, {"dwell_ns", o.dwell_ns}};
    for (const auto& [k, v] : o.params) io.initial_params[k] = v;
    io.shutdown_deadline = std::chrono::milliseconds(500);
    auto be = image_server::make_backend(io.backend);
    world = be.world;
    REQUIRE(world);
    if (o.focus_first)
      REQUIRE_FALSE(world->set_param("focus_step", std::round(world->truth().best_focus_step)));
    auto host = image_server::FakeDevicesHost::start(world, (dir / "fake").string());
    INFO((host.ok() ? "" : host.error().message()));
    REQUIRE(host.ok());
    fakes = std::move(host.value());

    const auto config = dir / "semservo.toml";
    std::ofstream cf(config);
    cf << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
       << "[runs]\ndir = \"runs\"\n";
    if (o.stage)
      cf << "[devices]\nstage = \"nv40\"\nstage_port = \"" << fakes->nv40_path() << "\"\n";
    cf.close();
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());
    io.authenticator = da->server;
    image = std::make_unique<image_server::ImageServer>(io, std::move(be));
    auto ip = image->start();
    INFO((ip.ok() ? "" : ip.error().message()));
    REQUIRE(ip.ok());
    image_port = *ip;
    control =
        start_rig_control_server(image_port, *da, config, control_port, std::chrono::seconds(5));
  }

  ~BackendRig() { stop_rig(control, image, dir, fakes); }

  std::unique_ptr<client::Client> client() { return connect_rig_client(dir, control_port); }
};

}  // namespace semservo::test
