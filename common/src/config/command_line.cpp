#include "semservo/config/command_line.hpp"

#include <cstdio>

#include <fmt/format.h>

#include "semservo/config/schema.hpp"

namespace semservo::config {

CommandLine::CommandLine(CLI::App& app, std::string program)
    : app_(app), program_(std::move(program)) {
  app_.add_option("--config", file_, "TOML configuration file (keys: docs/configuration.md)");
  app_.add_flag("--print-config", print_,
                "print the effective configuration (defaults, file, command line) as TOML and "
                "exit");
}

CLI::Option* CommandLine::add(const std::string& flag, std::string_view table, std::string_view key,
                              std::string help) {
  const Key* k = find_key(table, key);
  if (k == nullptr) throw std::logic_error(fmt::format("{}: no key [{}] {}", flag, table, key));
  if (help.empty())
    help = fmt::format("{} (default {}; [{}] {})", k->doc, value_text(*k, Config{}), table, key);
  auto& o = overrides_.emplace_back(Override{flag, std::string(table), std::string(key), {}});
  return app_.add_option(flag, o.text, help)->each([&o](const std::string&) { o.given = true; });
}

CLI::Option* CommandLine::add_switch(const std::string& flag, std::string_view table,
                                     std::string_view key, std::string value,
                                     const std::string& help) {
  if (find_key(table, key) == nullptr)
    throw std::logic_error(fmt::format("{}: no key [{}] {}", flag, table, key));
  auto& o = overrides_.emplace_back(
      Override{flag, std::string(table), std::string(key), std::move(value)});
  return app_.add_flag_callback(
      flag, [&o] { o.given = true; }, help);
}

void CommandLine::add_daemon_options(std::string_view table) {
  add("--listen", table, "listen");
  add("--tls-cert", "tls", "cert_file",
      "listen with TLS only: certificate chain file (PEM; default [tls] cert_file)");
  add("--tls-key", "tls", "key_file",
      "private key of --tls-cert (PEM, mode 0600; default [tls] key_file)");
  add("--queue-depth", table, "queue_depth")->check(CLI::Range(1, 1024));
  add("--max-message-mib", table, "max_message_mib")->check(CLI::Range(1, 4096));
  add("--port-file", table, "port_file");
  add("--log-level", table, "log_level");
}

core::Result<Config> CommandLine::load() const {
  auto c = load_config_or_defaults(file_);
  if (!c) return c;
  for (const auto& o : overrides_) {
    if (!o.given) continue;
    if (auto st = set_value(*c, o.table, o.key, o.text, o.flag)) return st;
  }
  return c;
}

int CommandLine::print(const Config& c) const {
  std::fputs(print_config(c).c_str(), stdout);
  return 0;
}

int CommandLine::fail(const std::string& why) const {
  std::fprintf(stderr, "%s: %s\n", program_.c_str(), why.c_str());
  return 2;
}

}  // namespace semservo::config
