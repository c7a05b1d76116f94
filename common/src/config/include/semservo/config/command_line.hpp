#pragma once
/// Command-line options that override keys of the configuration, so a daemon's or the CLI's
/// effective configuration is one config::Config (defaults, then --config FILE, then the flags)
/// that --print-config shows.
#include <deque>
#include <string>
#include <string_view>
#include <vector>

#include <CLI/CLI.hpp>

#include "semservo/config/config.hpp"

namespace semservo::config {

class CommandLine {
 public:
  /// Adds --config FILE and --print-config to `app`; `program` prefixes error messages.
  CommandLine(CLI::App& app, std::string program);

  /// Adds `flag VALUE` setting table.key; its help is the key's doc and default unless given.
  CLI::Option* add(const std::string& flag, std::string_view table, std::string_view key,
                   std::string help = "");
  /// Adds a flag without a value that sets table.key to `value`.
  CLI::Option* add_switch(const std::string& flag, std::string_view table, std::string_view key,
                          std::string value, const std::string& help);
  /// The flags both daemons take for their table: --listen, --queue-depth, --max-message-mib,
  /// --port-file, --log-level, and --tls-cert / --tls-key for [tls].
  void add_daemon_options(std::string_view table);

  /// After parsing: the defaults, then the file, then the flags given.
  core::Result<Config> load() const;
  /// --print-config was given: print_config() and exit 0.
  bool print_requested() const { return print_; }
  /// Prints print_config(c) to stdout and returns 0, the exit code of --print-config.
  int print(const Config& c) const;
  /// Prints "PROGRAM: why" to stderr and returns 2, the exit code of a configuration error.
  int fail(const std::string& why) const;

 private:
  struct Override {
    std::string flag, table, key, text;
    bool given = false;
  };
  CLI::App& app_;
  std::string program_;
  std::string file_;
  bool print_ = false;
  std::deque<Override> overrides_;  // stable addresses: CLI11 writes into them
};

}  // namespace semservo::config
