#pragma once
// What the integration rigs share: a private folder with generated keys, the control server
// started against an image server and waited on until its link has a frame, a client that
// logs in with the operator key, and the teardown.
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include <catch2/catch.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/tasks/service.hpp"

namespace semservo::test {

/// What a shell command printed (redirect stderr with 2>&1 to catch it) and its exit status
/// (-1 when it did not exit normally).
struct CommandRun {
  std::string output;
  int exit_code = -1;
};

inline CommandRun run_command(const std::string& cmd) {
  CommandRun r;
  FILE* p = ::popen(cmd.c_str(), "r");
  REQUIRE(p != nullptr);
  char buf[512];
  while (std::fgets(buf, sizeof buf, p) != nullptr) r.output += buf;
  const int status = ::pclose(p);
  if (WIFEXITED(status)) r.exit_code = WEXITSTATUS(status);
  return r;
}

/// A fresh folder under the temporary directory, `semservo-it-KIND-PID-N`.
inline std::filesystem::path make_rig_dir(const std::string& kind) {
  static int n = 0;
  auto dir = std::filesystem::temp_directory_path() /
             ("semservo-it-" + kind + "-" + std::to_string(::getpid()) + "-" + std::to_string(++n));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

/// Generates DIR/ID.key for each (id, role) and DIR/credentials.toml (mode 0600) accepting them
/// all.
inline void write_rig_keys(const std::filesystem::path& dir,
                           const std::vector<std::pair<std::string, auth::Role>>& keys) {
  std::ofstream creds(dir / "credentials.toml");
  for (const auto& [id, role] : keys) {
    const auto path = dir / (id + ".key");
    REQUIRE(auth::generate_key_file(path.string(), id, role).ok());
    std::ifstream f(path);
    creds << f.rdbuf() << "\n";
  }
  creds.close();
  ::chmod((dir / "credentials.toml").c_str(), 0600);
}

/// Starts an image server with `io` (its listen address, shutdown deadline and authenticator
/// filled in: ephemeral loopback port, 500 ms, `da`'s) on the backend io.backend names.
inline std::unique_ptr<image_server::ImageServer> start_rig_image_server(
    image_server::ImageServerOptions io, const auth::DaemonAuth& da, std::uint16_t& image_port) {
  io.listen = {"127.0.0.1", 0};
  io.shutdown_deadline = std::chrono::milliseconds(500);
  io.authenticator = da.server;
  auto image =
      std::make_unique<image_server::ImageServer>(io, image_server::make_backend(io.backend));
  auto ip = image->start();
  REQUIRE(ip.ok());
  image_port = *ip;
  return image;
}

/// Starts a control server on an ephemeral loopback port, linked to the image server on
/// `image_port`, and waits until its link holds a frame.
inline std::unique_ptr<control_server::ControlServer> start_rig_control_server(
    std::uint16_t image_port, const auth::DaemonAuth& da, const std::filesystem::path& config,
    std::uint16_t& control_port, std::chrono::milliseconds link_wait = std::chrono::seconds(10)) {
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", image_port};
  co.link.backoff_initial = std::chrono::milliseconds(20);
  co.link.authenticate = da.upstream;
  co.authenticator = da.server;
  co.config_file = config.string();
  co.shutdown_deadline = std::chrono::milliseconds(500);
  auto control = std::make_unique<control_server::ControlServer>(co, tasks::make_task_service);
  auto cp = control->start();
  REQUIRE(cp.ok());
  control_port = *cp;
  const auto end = std::chrono::steady_clock::now() + link_wait;
  while (control->link().latest() == nullptr && std::chrono::steady_clock::now() < end) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  REQUIRE(control->link().latest() != nullptr);
  return control;
}

/// A client on the control server at `port`, logged in with DIR/KEY_ID.key.
inline std::unique_ptr<client::Client> connect_rig_client(const std::filesystem::path& dir,
                                                          std::uint16_t port,
                                                          const std::string& key_id = "ops") {
  client::ClientOptions o;
  auto creds = auth::load_credentials((dir / (key_id + ".key")).string());
  REQUIRE(creds.ok());
  o.authenticate = auth::make_client_authenticate(*creds);
  auto c = std::make_unique<client::Client>(o);
  auto st = c->connect("127.0.0.1", port);
  INFO(st.message());
  REQUIRE_FALSE(st);
  return c;
}

/// Takes a rig down in the one order that is safe: the control server first (its tasks stop and
/// it lets go of the stage and of its image link), then the image server, then `hosted` in the
/// order given (what the image server or the control server drove: fake devices on
/// pseudo-terminals), then `dir` unless empty. Any of them may be null already; all end null.
template <class... Hosted>
void stop_rig(std::unique_ptr<control_server::ControlServer>& control,
              std::unique_ptr<image_server::ImageServer>& image, const std::filesystem::path& dir,
              std::unique_ptr<Hosted>&... hosted) {
  if (control) control->stop();
  control.reset();
  if (image) image->stop();
  image.reset();
  (hosted.reset(), ...);
  if (!dir.empty()) {
    std::error_code ec;
    std::filesystem::remove_all(dir, ec);
  }
}

}  // namespace semservo::test
