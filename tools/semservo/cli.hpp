#pragma once
/// Shared pieces of the semservo CLI: each command group lives in its own file and registers
/// its subcommands on the app.
#include <memory>
#include <stdexcept>
#include <string>

#include <CLI/CLI.hpp>

#include "semservo/client/client.hpp"
#include "semservo/config/config.hpp"
#include "semservo/io/rect.hpp"

namespace google::protobuf {
class Message;
}

namespace semservo::cli {

/// Options every command may use, and the exit code the chosen command sets.
struct Context {
  std::string server;  ///< control server: --server, else [client] server
  bool json = false;   ///< machine-readable output
  /// The effective configuration: defaults, --config FILE, then $SEMSERVO_KEY_FILE,
  /// $SEMSERVO_TLS_CA and the flags below over its [client] table.
  config::Config config;
  std::string key_file;  ///< pre-shared key (else SEMSERVO_KEY_FILE or [client])
  std::string key_id;
  std::string tls_ca_file;  ///< TLS when set (else SEMSERVO_TLS_CA or [client])
  std::string tls_server_name;
  int exit_code = 0;
};

/// Puts the environment and the flags over the [client] table of `ctx.config` and sets
/// ctx.server; run once, before any command.
void apply_client_flags(Context& ctx);
/// Client options carrying the credentials of the effective [client] table.
client::ClientOptions client_options(const Context& ctx);

/// The --roi option's region (io::parse_rect; empty = whole image); throws std::invalid_argument
/// naming the text.
inline cv::Rect roi_option(const std::string& text) {
  auto r = io::parse_rect(text, "--roi");
  if (!r) throw std::invalid_argument(r.error().message());
  return *r;
}

/// Connects to the control server named by --server.
core::Result<std::unique_ptr<client::Client>> open_client(const Context& ctx);

/// Exit codes of every command. The device commands (status, grab, get, set, sim truth) promise
/// only the first five: they report busy, cancelled and denied as kFailed.
enum Exit {
  kOk = 0,
  kFailed = 1,
  kUnreachable = 3,
  kRejected = 4,
  kTimeout = 5,
  kBusy = 6,
  kCancelled = 7,
  kDenied = 8
};

/// The exit code a task or device-control command returns for an error.
int exit_code_for(const core::Error& e);

/// Prints the error on stderr (and as a JSON line on stdout with --json); returns exit_code.
int report_failure(const Context& ctx, const core::Error& e, int exit_code);

/// A message as JSON with the .proto field names; print_defaults also prints fields that hold
/// their default value.
std::string to_json_string(const google::protobuf::Message& m, bool print_defaults);

void add_device_commands(CLI::App& app, Context& ctx);      // status, grab, get, set, sim truth
void add_task_commands(CLI::App& app, Context& ctx);        // run, cancel, runs, stage, gripper
void add_analyze_quality(CLI::App& analyze, Context& ctx);  // analyze snr, analyze sharpness
void add_analyze_drift(CLI::App& analyze, Context& ctx);    // analyze drift
void add_analyze_focus(CLI::App& analyze, Context& ctx);    // analyze focus-stack, shape-from-focus
void add_analyze_destripe(CLI::App& analyze, Context& ctx);       // analyze destripe
void add_analyze_scan_geometry(CLI::App& analyze, Context& ctx);  // analyze scan-geometry

}  // namespace semservo::cli
