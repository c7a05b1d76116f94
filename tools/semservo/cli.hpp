#pragma once
/// Shared pieces of the semservo CLI: each command group lives in its own file and registers
/// its subcommands on the app.
#include <stdexcept>
#include <string>

#include <CLI/CLI.hpp>

#include "semservo/client/client.hpp"
#include "semservo/io/rect.hpp"

namespace semservo::cli {

/// Options every command may use, and the exit code the chosen command sets.
struct Context {
  std::string server = "127.0.0.1:7002";  ///< control server
  std::string config_file;                ///< TOML config (optional)
  bool json = false;                      ///< machine-readable output
  std::string key_file;                   ///< pre-shared key (else SEMSERVO_KEY_FILE or [client])
  std::string key_id;
  std::string tls_ca_file;  ///< TLS when set (else SEMSERVO_TLS_CA or [client])
  std::string tls_server_name;
  int exit_code = 0;
};

/// Client options carrying the credentials named by --key, SEMSERVO_KEY_FILE or the config.
client::ClientOptions client_options(const Context& ctx);

/// The --roi option's region (io::parse_rect; empty = whole image); throws std::invalid_argument
/// naming the text.
inline cv::Rect roi_option(const std::string& text) {
  auto r = io::parse_rect(text, "--roi");
  if (!r) throw std::invalid_argument(r.error().message());
  return *r;
}

void add_device_commands(CLI::App& app, Context& ctx);      // status, grab, get, set, sim truth
void add_task_commands(CLI::App& app, Context& ctx);        // run, cancel, runs, stage, gripper
void add_analyze_quality(CLI::App& analyze, Context& ctx);  // analyze snr, analyze sharpness
void add_analyze_drift(CLI::App& analyze, Context& ctx);    // analyze drift
void add_analyze_focus(CLI::App& analyze, Context& ctx);    // analyze focus-stack, shape-from-focus

}  // namespace semservo::cli
