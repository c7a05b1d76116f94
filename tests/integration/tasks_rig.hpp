#pragma once
// Both daemons in-process with authentication on, a fake NV 40/3 on a pseudo-terminal as the
// stage, and a runs folder in a temporary directory; clients log in with per-role keys.
#include <sys/stat.h>

#include <filesystem>
#include <fstream>
#include <thread>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/plants.hpp"
#include "semservo/image_server/image_server.hpp"

namespace semservo::test {

namespace fs = std::filesystem;

class TasksRig {
 public:
  fs::path dir;
  fs::path config;
  std::shared_ptr<hw::InMemoryPiezoPlant> plant = std::make_shared<hw::InMemoryPiezoPlant>();
  std::unique_ptr<hw::FakeNv40> nv40;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t image_port = 0, control_port = 0;

  TasksRig() {
    dir = make_rig_dir("tasks");
    write_rig_keys(dir, {{"ops", auth::Role::operator_},
                         {"watcher", auth::Role::viewer},
                         {"link", auth::Role::operator_}});

    nv40 = std::make_unique<hw::FakeNv40>(plant);
    REQUIRE_FALSE(nv40->start());
    config = dir / "semservo.toml";
    std::ofstream(config) << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
                          << "max_failures = 3\nlockout_s = 30\n"
                          << "[runs]\ndir = \"runs\"\n"
                          << "[devices]\nstage = \"nv40\"\nstage_port = \"" << nv40->device_path()
                          << "\"\n"
                          << "[tasks.quality-monitor]\nmin_snr_db = 3.0\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());

    image_server::ImageServerOptions io;
    io.initial_params = {{"width", 128}, {"height", 128}, {"dwell_ns", 200}};
    image = start_rig_image_server(io, *da, image_port);

    control = start_rig_control_server(image_port, *da, config, control_port);
  }

  ~TasksRig() { stop_rig(control, image, dir, nv40); }

  /// A client logged in with `key` ("ops", "watcher"); REQUIREs success.
  std::unique_ptr<client::Client> client(const std::string& key) {
    auto c = std::make_unique<client::Client>(options(key));
    auto st = c->connect("127.0.0.1", control_port);
    INFO(st.message());
    REQUIRE_FALSE(st);
    return c;
  }

  client::ClientOptions options(const std::string& key) {
    client::ClientOptions o;
    auto creds = auth::load_credentials((dir / (key + ".key")).string());
    REQUIRE(creds.ok());
    o.authenticate = auth::make_client_authenticate(*creds);
    return o;
  }

  static bool eventually(const std::function<bool()>& pred,
                         std::chrono::milliseconds timeout = std::chrono::milliseconds(5000)) {
    const auto end = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < end) {
      if (pred()) return true;
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return pred();
  }
};

}  // namespace semservo::test
