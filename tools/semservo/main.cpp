#include <cstdio>
#include <exception>
#include <stdexcept>

#include "cli.hpp"
#include "semservo/config/command_line.hpp"

int main(int argc, char** argv) {
  using namespace semservo::cli;
  CLI::App app{"semservo: automation of a scanning electron microscope"};
  // One subcommand, unless --print-config (checked once the options are read, below).
  app.require_subcommand(0, 1);
  Context ctx;
  semservo::config::CommandLine cl(app, "semservo");
  app.add_option("--server", ctx.server,
                 "control server HOST:PORT (default: [client] server, else 127.0.0.1:7002)");
  app.add_flag("--json", ctx.json, "print JSON lines instead of text");
  app.add_option("--key", ctx.key_file,
                 "pre-shared key file (default: $SEMSERVO_KEY_FILE or [client] key_file)");
  app.add_option("--key-id", ctx.key_id, "key id within the key file (default: its first key)");
  app.add_option("--tls-ca", ctx.tls_ca_file,
                 "connect with TLS, trusting this CA (or pinned server certificate) file "
                 "(default: $SEMSERVO_TLS_CA or [client] tls_ca_file; none: plain TCP)");
  app.add_option("--tls-server-name", ctx.tls_server_name,
                 "name the server's certificate must carry (default: [client] tls_server_name, "
                 "else the host of --server)");

  add_device_commands(app, ctx);
  add_task_commands(app, ctx);
  CLI::App* analyze = app.add_subcommand("analyze", "offline analysis of saved images");
  analyze->require_subcommand(1);
  add_analyze_quality(*analyze, ctx);
  add_analyze_drift(*analyze, ctx);
  add_analyze_focus(*analyze, ctx);
  add_analyze_destripe(*analyze, ctx);
  add_analyze_scan_geometry(*analyze, ctx);

  // Before any command runs: the effective configuration, or --print-config.
  app.parse_complete_callback([&] {
    auto c = cl.load();
    if (!c) throw std::runtime_error(c.error().message());
    ctx.config = std::move(*c);
    apply_client_flags(ctx);
    if (cl.print_requested()) {
      cl.print(ctx.config);
      throw CLI::Success();
    }
    if (app.get_subcommands().empty()) throw CLI::RequiredError::Subcommand(1);
  });
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "semservo: %s\n", e.what());
    return 1;
  }
  return ctx.exit_code;
}
