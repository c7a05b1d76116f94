#include <cstdio>
#include <exception>

#include "cli.hpp"

int main(int argc, char** argv) {
  using namespace semservo::cli;
  CLI::App app{"semservo: automation of a scanning electron microscope"};
  app.require_subcommand(1);
  Context ctx;
  app.add_option("--server", ctx.server, "control server HOST:PORT")->capture_default_str();
  app.add_option("--config", ctx.config_file, "TOML configuration file");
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
