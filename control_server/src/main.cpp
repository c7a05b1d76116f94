// semservo-control-server: the daemon on the work PC.
#include <csignal>
#include <cstdio>

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/core/process.hpp"
#include "semservo/dashboard/dashboard.hpp"
#include "semservo/tasks/service.hpp"

using namespace semservo;

int main(int argc, char** argv) {
  core::limit_malloc_arenas();
  // Catch SIGINT/SIGTERM from the start: one arriving during start-up still shuts down cleanly.
  boost::asio::io_context sig_io;
  boost::asio::signal_set signals(sig_io, SIGINT, SIGTERM);
  CLI::App app{"semservo-control-server: image-server link, frame service and tasks"};
  std::string config, listen, image_server, port_file, log_level, dashboard, dashboard_port_file;
  std::size_t queue_depth = 0, max_mib = 0;
  bool insecure_no_auth = false;
  auth::TlsFlags tls_flags;
  app.add_option("--config", config, "TOML configuration file ([control_server] table)");
  app.add_option("--listen", listen,
                 "HOST:PORT to listen on (default 127.0.0.1:7002; port 0 = ephemeral)");
  app.add_option("--image-server", image_server, "image server HOST:PORT (default 127.0.0.1:7001)");
  app.add_option("--tls-cert", tls_flags.cert_file,
                 "listen with TLS only: certificate chain file (PEM; default [tls] cert_file)");
  app.add_option("--tls-key", tls_flags.key_file,
                 "private key of --tls-cert (PEM, mode 0600; default [tls] key_file)");
  app.add_option("--image-server-tls-ca", tls_flags.ca_file,
                 "reach the image server with TLS, trusting this CA (or pinned certificate) file "
                 "(default [tls] ca_file)");
  app.add_option(
      "--image-server-tls-name", tls_flags.server_name,
      "name the image server's certificate must carry (default [tls] server_name, else its host)");
  app.add_flag("--insecure-no-auth", insecure_no_auth,
               "without [auth] credentials, serve clients (and dashboard browsers) from any "
               "address (default: loopback only, and a non-loopback --listen is refused)");
  app.add_option("--queue-depth", queue_depth, "default frames queued per subscriber")
      ->check(CLI::Range(1, 1024));
  app.add_option("--max-message-mib", max_mib, "largest message accepted or sent, MiB")
      ->check(CLI::Range(1, 4096));
  app.add_option("--port-file", port_file, "write the bound port to this file");
  app.add_option("--log-level", log_level, "trace, debug, info, warn, error");
  app.add_option("--dashboard", dashboard,
                 "web dashboard HOST:PORT (default 127.0.0.1:7003 or [dashboard] listen; port 0 = "
                 "ephemeral; off = none)");
  app.add_option("--dashboard-port-file", dashboard_port_file,
                 "write the dashboard's bound port to this file");
  CLI11_PARSE(app, argc, argv);

  control_server::ControlServerOptions opts;
  if (!config.empty()) {
    if (auto st = control_server::load_config(config, opts)) {
      std::fprintf(stderr, "semservo-control-server: %s\n", st.message().c_str());
      return 2;
    }
    auto da = auth::load_daemon_auth(config, "control server");
    if (!da) {
      std::fprintf(stderr, "semservo-control-server: %s\n", da.error().message().c_str());
      return 2;
    }
    opts.authenticator = da->server;
    opts.link.authenticate = da->upstream;
  }
  for (auto [text, target, flag] :
       {std::tuple{&listen, &opts.listen, "--listen"},
        std::tuple{&image_server, &opts.link.image_server, "--image-server"}}) {
    if (text->empty()) continue;
    auto ep = net::parse_endpoint(*text);
    if (!ep) {
      std::fprintf(stderr, "semservo-control-server: %s: %s\n", flag, ep.error().message().c_str());
      return 2;
    }
    *target = *ep;
  }
  {
    auto tls = auth::load_daemon_tls(config, tls_flags);
    if (!tls) {
      std::fprintf(stderr, "semservo-control-server: %s\n", tls.error().message().c_str());
      return 2;
    }
    opts.tls = tls->server;
    opts.link.tls = tls->upstream;
    opts.link.tls_server_name = tls->upstream_name;
  }
  opts.insecure_no_auth = insecure_no_auth;
  if (queue_depth) opts.session.frame_queue_depth = queue_depth;
  if (max_mib) opts.session.max_message_bytes = opts.link.session.max_message_bytes = max_mib << 20;
  if (!port_file.empty()) opts.port_file = port_file;
  if (!log_level.empty()) opts.log_level = log_level;
  spdlog::set_level(spdlog::level::from_str(opts.log_level));

  auto dash_opts = dashboard::load_dashboard_options(config);
  if (!dash_opts) {
    std::fprintf(stderr, "semservo-control-server: %s\n", dash_opts.error().message().c_str());
    return 2;
  }
  if (dashboard == "off" || dashboard == "none") {
    dash_opts->reset();
  } else if (!dashboard.empty()) {
    auto ep = net::parse_endpoint(dashboard);
    if (!ep) {
      std::fprintf(stderr, "semservo-control-server: --dashboard: %s\n",
                   ep.error().message().c_str());
      return 2;
    }
    if (!*dash_opts) dash_opts->emplace().web_root = dashboard::default_web_root();
    (*dash_opts)->listen = *ep;
  }
  if (*dash_opts) {
    (*dash_opts)->port_file = dashboard_port_file;
    (*dash_opts)->insecure_no_auth = insecure_no_auth;
  }

  try {
    control_server::ControlServer server(opts, tasks::make_task_service);
    auto port = server.start();
    if (!port) {
      std::fprintf(stderr, "semservo-control-server: %s\n", port.error().message().c_str());
      return 1;
    }
    std::printf("semservo-control-server listening on %s:%u%s%s\n", opts.listen.host.c_str(),
                static_cast<unsigned>(*port), opts.tls ? " (TLS)" : "",
                net::auth_mode_note(opts.authenticator != nullptr, opts.insecure_no_auth));
    // The dashboard is an addition: when its port is taken the control server still runs.
    std::unique_ptr<dashboard::Dashboard> dash;
    if (*dash_opts) {
      const std::string dhost = (*dash_opts)->listen.host;
      tasks::TaskRunner* runner =
          server.task_service() ? tasks::runner_of(*server.task_service()) : nullptr;
      dash = std::make_unique<dashboard::Dashboard>(std::move(**dash_opts), server.link(), runner);
      auto dport = dash->start();
      if (dport) {
        std::printf("dashboard: http://%s:%u/\n", dhost.c_str(), static_cast<unsigned>(*dport));
      } else if (dport.error().code == make_error_code(core::Errc::failed_precondition)) {
        // An unsafe configuration (no keys on a non-loopback address) is not skipped over.
        std::fprintf(stderr, "semservo-control-server: %s\n", dport.error().message().c_str());
        server.stop();
        return 2;
      } else {
        spdlog::error("{}; continuing without the dashboard", dport.error().message());
        dash.reset();
      }
    }
    std::fflush(stdout);
    signals.async_wait([](const boost::system::error_code&, int sig) {
      spdlog::info("signal {}: shutting down", sig);
    });
    sig_io.run();
    if (dash) dash->stop();
    server.stop();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "semservo-control-server: %s\n", e.what());
    return 1;
  }
  return 0;
}
