// semservo-image-server: the daemon on the SEM PC.
#include <csignal>
#include <cstdio>

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>

#include "semservo/auth/net_auth.hpp"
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
  std::string config, listen, backend, scan_mode, port_file, log_level, fake_devices_dir;
  int bit_depth = 0;
  bool virtual_time = false, insecure_no_auth = false;
  std::size_t queue_depth = 0, max_mib = 0;
  std::vector<std::string> sets;
  auth::TlsFlags tls_flags;
  app.add_option("--config", config, "TOML configuration file ([image_server] and [scan] tables)");
  app.add_option("--listen", listen,
                 "HOST:PORT to listen on (default 127.0.0.1:7001; port 0 = ephemeral)");
  app.add_option("--tls-cert", tls_flags.cert_file,
                 "listen with TLS only: certificate chain file (PEM; default [tls] cert_file)");
  app.add_option("--tls-key", tls_flags.key_file,
                 "private key of --tls-cert (PEM, mode 0600; default [tls] key_file)");
  app.add_flag("--insecure-no-auth", insecure_no_auth,
               "without [auth] credentials, serve clients from any address (default: loopback "
               "only, and a non-loopback --listen is refused)");
  app.add_option("--backend", backend, "scan backend: synthetic or sim");
  app.add_option("--scan-mode", scan_mode, "continuous or single")
      ->check(CLI::IsMember({"continuous", "single"}));
  app.add_option("--bit-depth", bit_depth, "frame bit depth, 8 or 16")
      ->check(CLI::IsMember({8, 16}));
  app.add_flag("--virtual-time", virtual_time, "scan on a virtual clock as fast as frames render");
  app.add_option("--queue-depth", queue_depth, "default frames queued per subscriber")
      ->check(CLI::Range(1, 1024));
  app.add_option("--max-message-mib", max_mib, "largest message accepted or sent, MiB")
      ->check(CLI::Range(1, 4096));
  app.add_option("--set", sets, "initial SEM parameter NAME=VALUE (repeatable)");
  app.add_option("--port-file", port_file, "write the bound port to this file");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error");
  app.add_option("--fake-devices", fake_devices_dir,
                 "sim backend: host a fake NV 40/3 and MM3A on pseudo-terminals acting on the "
                 "simulated stage; their paths go to DIR/devices.json");
  CLI11_PARSE(app, argc, argv);

  image_server::ImageServerOptions opts;
  if (!config.empty()) {
    if (auto st = image_server::load_config(config, opts)) {
      std::fprintf(stderr, "semservo-image-server: %s\n", st.message().c_str());
      return 2;
    }
    auto da = auth::load_daemon_auth(config, "image server");
    if (!da) {
      std::fprintf(stderr, "semservo-image-server: %s\n", da.error().message().c_str());
      return 2;
    }
    opts.authenticator = da->server;
  }
  {
    auto tls = auth::load_daemon_tls(config, tls_flags);
    if (!tls) {
      std::fprintf(stderr, "semservo-image-server: %s\n", tls.error().message().c_str());
      return 2;
    }
    opts.tls = tls->server;
  }
  if (!listen.empty()) {
    auto ep = net::parse_endpoint(listen);
    if (!ep) {
      std::fprintf(stderr, "semservo-image-server: --listen: %s\n", ep.error().message().c_str());
      return 2;
    }
    opts.listen = *ep;
  }
  opts.insecure_no_auth = insecure_no_auth;
  if (!backend.empty()) opts.backend.kind = backend;
  if (!scan_mode.empty()) opts.continuous = scan_mode == "continuous";
  if (bit_depth) opts.backend.bit_depth = bit_depth;
  if (virtual_time) opts.backend.real_time = false;
  if (queue_depth) opts.session.frame_queue_depth = queue_depth;
  if (max_mib) opts.session.max_message_bytes = max_mib << 20;
  if (!port_file.empty()) opts.port_file = port_file;
  if (!log_level.empty()) opts.log_level = log_level;
  for (const auto& kv : sets) {
    const auto eq = kv.find('=');
    double v = 0;
    try {
      if (eq == std::string::npos) throw std::invalid_argument("no '='");
      v = std::stod(kv.substr(eq + 1));
    } catch (const std::exception&) {
      std::fprintf(stderr, "semservo-image-server: --set %s: expected NAME=NUMBER\n", kv.c_str());
      return 2;
    }
    opts.initial_params[kv.substr(0, eq)] = v;
  }
  spdlog::set_level(spdlog::level::from_str(opts.log_level));

  try {
    image_server::Backend be = image_server::make_backend(opts.backend);
    std::unique_ptr<image_server::FakeDevicesHost> fakes;
    if (!fake_devices_dir.empty()) {
      auto h = image_server::FakeDevicesHost::start(be.world, fake_devices_dir);
      if (!h) {
        std::fprintf(stderr, "semservo-image-server: --fake-devices: %s\n",
                     h.error().message().c_str());
        return 2;
      }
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
