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
  std::string sim_table;  ///< lines of the [sim] table
  std::map<std::string, double> params;  ///< extra initial SEM parameters
};

class SimTasksRig {
 public:
  fs::path dir;
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t image_port = 0, control_port = 0;

  explicit SimTasksRig(const SimRigOptions& so) {
    static int n = 0;
    dir = fs::temp_directory_path() / ("semservo-it-sim-" + std::to_string(::getpid()) + "-" + std::to_string(++n));
    fs::remove_all(dir);
    fs::create_directories(dir);
    REQUIRE(auth::generate_key_file((dir / "ops.key").string(), "ops", auth::Role::operator_).ok());
    REQUIRE(auth::generate_key_file((dir / "link.key").string(), "link", auth::Role::operator_).ok());
    {
      std::ofstream creds(dir / "credentials.toml");
      for (const char* id : {"ops", "link"}) {
        std::ifstream f(dir / (std::string(id) + ".key"));
        creds << f.rdbuf() << "\n";
      }
    }
    ::chmod((dir / "credentials.toml").c_str(), 0600);
    const fs::path config = dir / "semservo.toml";
    std::ofstream(config) << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
                          << "[runs]\ndir = \"runs\"\n"
                          << "[sim]\n" << so.sim_table << "\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());

    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.initial_params = {{"width", so.size_px}, {"height", so.size_px}, {"dwell_ns", so.dwell_ns}};
    for (const auto& [k, v] : so.params) io.initial_params[k] = v;
    io.backend.kind = "sim";
    io.backend.real_time = false;
    io.backend.config_file = config.string();
    io.shutdown_deadline = std::chrono::milliseconds(500);
    io.authenticator = da->server;
    image = std::make_unique<image_server::ImageServer>(io, image_server::make_backend(io.backend));
    auto ip = image->start();
    REQUIRE(ip.ok());
    image_port = *ip;

    control_server::ControlServerOptions co;
    co.listen = {"127.0.0.1", 0};
    co.link.image_server = {"127.0.0.1", image_port};
    co.link.backoff_initial = std::chrono::milliseconds(20);
    co.link.authenticate = da->upstream;
    co.authenticator = da->server;
    co.config_file = config.string();
    co.shutdown_deadline = std::chrono::milliseconds(500);
    control = std::make_unique<control_server::ControlServer>(co);
    auto cp = control->start();
    REQUIRE(cp.ok());
    control_port = *cp;
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(10);
    while (control->link().latest() == nullptr && std::chrono::steady_clock::now() < end)
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    REQUIRE(control->link().latest() != nullptr);
  }

  ~SimTasksRig() {
    if (control) control->stop();
    control.reset();
    if (image) image->stop();
    image.reset();
    std::error_code ec;
    fs::remove_all(dir, ec);
  }

  /// The simulated world (truth for the tests only).
  sim::World& world() {
    auto* s = dynamic_cast<sim::SimScanController*>(&image->scan());
    REQUIRE(s != nullptr);
    return *s->world();
  }

  std::unique_ptr<client::Client> client() {
    client::ClientOptions o;
    auto creds = auth::load_credentials((dir / "ops.key").string());
    REQUIRE(creds.ok());
    o.authenticate = auth::make_client_authenticate(*creds);
    auto c = std::make_unique<client::Client>(o);
    auto st = c->connect("127.0.0.1", control_port);
    INFO(st.message());
    REQUIRE_FALSE(st);
    return c;
  }
};

}  // namespace semservo::test
