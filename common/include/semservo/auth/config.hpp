#pragma once
/// The TOML configuration shared by both daemons and the CLI: addresses, credential files,
/// limits and task parameter defaults. Relative paths are resolved against the file's folder.
///
///   [image_server]   listen, credentials
///   [control_server] listen, image_server, credentials, key_file, key_id, dashboard, runs_dir,
///                    web_root
///   [client]         server, key_file, key_id
///   [limits]         max_message_bytes, auth_max_failures, auth_lockout_s
///   [tasks.NAME]     default parameters of task NAME (numbers, integers, booleans, strings)
#include <cstdint>
#include <map>
#include <string>
#include <variant>

#include "semservo/core/error.hpp"

namespace semservo::auth {

/// A task parameter default as written in the file.
using ConfigValue = std::variant<double, std::int64_t, bool, std::string>;

struct Config {
  std::string source;  ///< path of the file read, empty for built-in defaults

  struct ImageServer {
    std::string listen = "127.0.0.1:7001";
    std::string credentials;  ///< key file of accepted clients; empty = no authentication
  } image_server;

  struct ControlServer {
    std::string listen = "127.0.0.1:7002";
    std::string image_server = "127.0.0.1:7001";
    std::string credentials;  ///< key file of accepted clients; empty = no authentication
    std::string key_file;     ///< its own key toward the image server
    std::string key_id;
    std::string dashboard = "127.0.0.1:7080";  ///< empty = no dashboard
    std::string runs_dir = "runs";
    std::string web_root;  ///< dashboard static files; empty = the build's copy
  } control_server;

  struct Client {
    std::string server = "127.0.0.1:7002";
    std::string key_file;
    std::string key_id;
  } client;

  struct Limits {
    std::uint64_t max_message_bytes = 64ull << 20;
    int auth_max_failures = 5;
    double auth_lockout_s = 10;
  } limits;

  std::map<std::string, std::map<std::string, ConfigValue>> task_defaults;
};

/// Reads and validates a config file; unknown sections or keys are errors naming them, so a
/// typo never silently falls back to a default.
core::Result<Config> load_config(const std::string& path);

}  // namespace semservo::auth
