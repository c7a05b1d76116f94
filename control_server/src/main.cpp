// semservo-control-server: the daemon on the work PC.
#include <csignal>
#include <cstdio>

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/signal_set.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/config/command_line.hpp"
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
  config::CommandLine cl(app, "semservo-control-server");
  cl.add_daemon_options("control_server");
  cl.add("--image-server", "control_server", "image_server");
  cl.add("--image-server-tls-ca", "tls", "ca_file",
         "reach the image server with TLS, trusting this CA (or pinned certificate) file "
         "(default [tls] ca_file)");
  cl.add("--image-server-tls-name", "tls", "server_name",
         "name the image server's certificate must carry (default [tls] server_name, else its "
         "host)");
  cl.add("--dashboard", "dashboard", "listen",
         "web dashboard HOST:PORT (default 127.0.0.1:7003 or [dashboard] listen; port 0 = "
         "ephemeral; off = none)")
      ->transform(CLI::Transformer({{"off", ""}, {"none", ""}}));
  bool insecure_no_auth = false;
  std::string dashboard_port_file;
  app.add_flag("--insecure-no-auth", insecure_no_auth,
               "without [auth] credentials, serve clients (and dashboard browsers) from any "
               "address (default: loopback only, and a non-loopback --listen is refused)");
  app.add_option("--dashboard-port-file", dashboard_port_file,
                 "write the dashboard's bound port to this file");
  CLI11_PARSE(app, argc, argv);

  auto cfg = cl.load();
  if (!cfg) return cl.fail(cfg.error().message());
  control_server::ControlServerOptions opts;
  if (auto st = control_server::apply_config(*cfg, opts)) return cl.fail(st.message());
  if (cl.print_requested()) return cl.print(*cfg);
  auto da = auth::load_daemon_auth(cfg->auth, "control server");
  if (!da) return cl.fail(da.error().message());
  opts.authenticator = da->server;
  opts.link.authenticate = da->upstream;
  auto tls = auth::load_daemon_tls(cfg->tls);
  if (!tls) return cl.fail(tls.error().message());
  opts.tls = tls->server;
  opts.link.tls = tls->upstream;
  opts.link.tls_server_name = tls->upstream_name;
  opts.insecure_no_auth = insecure_no_auth;
  spdlog::set_level(spdlog::level::from_str(opts.log_level));
  auto dash_opts = dashboard::load_dashboard_options(*cfg);
  if (!dash_opts) return cl.fail(dash_opts.error().message());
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
