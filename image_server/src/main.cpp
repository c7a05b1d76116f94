// semservo-image-server: the daemon on the SEM PC.
#include <csignal>
#include <cstdio>

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/config/command_line.hpp"
#include "semservo/core/process.hpp"
#include "semservo/image_server/fake_devices_host.hpp"
#include "semservo/image_server/image_server.hpp"

using namespace semservo;

int main(int argc, char** argv) {
  core::limit_malloc_arenas();
  // Catch SIGINT/SIGTERM from the start: one arriving during start-up still shuts down cleanly.
  boost::asio::io_context sig_io;
  boost::asio::signal_set signals(sig_io, SIGINT, SIGTERM);
  CLI::App app{"semservo-image-server: scan backend -> frame publisher and SEM parameter service"};
  config::CommandLine cl(app, "semservo-image-server");
  cl.add_daemon_options("image_server");
  bool insecure_no_auth = false;
  std::string fake_devices_dir;
  std::vector<std::string> sets;
  app.add_flag("--insecure-no-auth", insecure_no_auth,
               "without [auth] credentials, serve clients from any address (default: loopback "
               "only, and a non-loopback --listen is refused)");
  cl.add("--backend", "image_server", "backend");
  cl.add("--daq", "external_scan", "daq");
  cl.add("--column", "external_scan", "column");
  cl.add("--scan-mode", "image_server", "scan_mode")
      ->check(CLI::IsMember({"continuous", "single"}));
  cl.add("--bit-depth", "image_server", "bit_depth")->check(CLI::IsMember({"8", "16"}));
  cl.add_switch("--virtual-time", "image_server", "real_time", "false",
                "scan on a virtual clock as fast as frames render");
  app.add_option("--set", sets, "initial SEM parameter NAME=VALUE (repeatable)");
  app.add_option("--fake-devices", fake_devices_dir,
                 "sim backend or external-scan with --daq sim: host a fake NV 40/3, MM3A and "
                 "the gripper's DAQ on pseudo-terminals acting on the simulated stage, "
                 "manipulator and gripper; their paths go to DIR/devices.json");
  CLI11_PARSE(app, argc, argv);

  auto cfg = cl.load();
  if (!cfg) return cl.fail(cfg.error().message());
  for (const auto& kv : sets)
    if (auto st = config::set_scan_value(*cfg, kv)) return cl.fail(st.message());
  image_server::ImageServerOptions opts;
  if (auto st = image_server::apply_config(*cfg, opts)) return cl.fail(st.message());
  if (cl.print_requested()) return cl.print(*cfg);
  auto da = auth::load_daemon_auth(cfg->auth, "image server");
  if (!da) return cl.fail(da.error().message());
  opts.authenticator = da->server;
  auto tls = auth::load_daemon_tls(cfg->tls);
  if (!tls) return cl.fail(tls.error().message());
  opts.tls = tls->server;
  opts.insecure_no_auth = insecure_no_auth;
  spdlog::set_level(spdlog::level::from_str(opts.log_level));

  try {
    image_server::Backend be = image_server::make_backend(opts.backend);
    std::unique_ptr<image_server::FakeDevicesHost> fakes;
    if (!fake_devices_dir.empty()) {
      auto h = image_server::FakeDevicesHost::start(be.world, fake_devices_dir);
      if (!h) return cl.fail("--fake-devices: " + h.error().message());
      fakes = std::move(h.value());
      std::printf("fake nv40 %s\nfake mm3a %s\n", fakes->nv40_path().c_str(),
                  fakes->mm3a_path().c_str());
    }
    image_server::ImageServer server(opts, std::move(be));
    auto port = server.start();
    if (!port) {
      std::fprintf(stderr, "semservo-image-server: %s\n", port.error().message().c_str());
      return 1;
    }
    std::printf("semservo-image-server listening on %s:%u%s%s\n", opts.listen.host.c_str(),
                static_cast<unsigned>(*port), opts.tls ? " (TLS)" : "",
                net::auth_mode_note(opts.authenticator != nullptr, opts.insecure_no_auth));
    std::fflush(stdout);
    signals.async_wait([](const boost::system::error_code&, int sig) {
      spdlog::info("signal {}: shutting down", sig);
    });
    sig_io.run();
    server.stop();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "semservo-image-server: %s\n", e.what());
    return 1;
  }
  return 0;
}
