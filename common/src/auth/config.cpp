#include "semservo/auth/config.hpp"

#include <algorithm>
#include <cstdlib>
#include <filesystem>
#include <optional>
#include <set>

#include <fmt/format.h>
#include <toml++/toml.h>

namespace semservo::auth {

using core::Errc;
using core::Error;
namespace fs = std::filesystem;

namespace {

struct Reader {
  std::string path;
  fs::path base;
  std::string error;

  bool fail(std::string why) {
    if (error.empty()) error = fmt::format("config {}: {}", path, why);
    return false;
  }

  bool check_keys(const toml::table& t, std::string_view section, std::set<std::string> allowed) {
    for (const auto& [k, v] : t) {
      if (!allowed.count(std::string(k.str()))) {
        return fail(fmt::format("unknown key '{}' in [{}]", k.str(), section));
      }
    }
    return true;
  }

  bool str(const toml::table& t, std::string_view section, const char* key, std::string& out,
           bool is_path = false) {
    const toml::node* n = t.get(key);
    if (n == nullptr) return true;
    auto s = n->value<std::string>();
    if (!s) return fail(fmt::format("[{}] {} must be a string", section, key));
    out = *s;
    if (is_path && !out.empty()) {
      if (out.rfind("~/", 0) == 0 && std::getenv("HOME") != nullptr) {
        out = (fs::path(std::getenv("HOME")) / out.substr(2)).string();
      } else if (fs::path(out).is_relative()) {
        out = (base / out).lexically_normal().string();
      }
    }
    return true;
  }

  bool choice(const toml::table& t, std::string_view section, const char* key, std::string& out,
              std::set<std::string> allowed) {
    if (!str(t, section, key, out)) return false;
    if (!allowed.count(out)) {
      std::string list;
      for (const auto& a : allowed) list += (list.empty() ? "" : ", ") + a;
      return fail(fmt::format("[{}] {} = '{}' is not one of: {}", section, key, out, list));
    }
    return true;
  }

  /// One number (every axis) or an array of three (x, y, z), each in [min, max]; `given` tells
  /// whether the key was there.
  bool per_axis(const toml::table& t, std::string_view section, const char* key,
                std::array<double, 3>& out, double min, double max, std::string_view range_name,
                bool* given = nullptr) {
    const toml::node* n = t.get(key);
    if (given != nullptr) *given = n != nullptr;
    if (n == nullptr) return true;
    auto number = [](const toml::node& x) -> std::optional<double> {
      if (auto i = x.value_exact<std::int64_t>()) return static_cast<double>(*i);
      if (auto d = x.value_exact<double>()) return *d;
      return std::nullopt;
    };
    std::array<double, 3> v{};
    if (const auto* a = n->as_array()) {
      if (a->size() != 3) {
        return fail(
            fmt::format("[{}] {} must be one number or an array of 3 (x, y, z), got {} values",
                        section, key, a->size()));
      }
      for (std::size_t i = 0; i < 3; ++i) {
        auto x = number((*a)[i]);
        if (!x) return fail(fmt::format("[{}] {}[{}] must be a number", section, key, i));
        v[i] = *x;
      }
    } else if (auto x = number(*n)) {
      v.fill(*x);
    } else {
      return fail(fmt::format("[{}] {} must be a number or an array of 3 numbers", section, key));
    }
    for (std::size_t i = 0; i < 3; ++i) {
      if (!(v[i] >= min && v[i] <= max)) {
        return fail(fmt::format("[{}] {}{} = {} is outside {} [{}, {}]", section, key,
                                n->is_array() ? fmt::format("[{}]", i) : std::string(), v[i],
                                range_name, min, max));
      }
    }
    out = v;
    return true;
  }

  template <class T>
  bool num(const toml::table& t, std::string_view section, const char* key, T& out, double min,
           double max) {
    const toml::node* n = t.get(key);
    if (n == nullptr) return true;
    std::optional<double> v;
    if (auto i = n->value_exact<std::int64_t>())
      v = static_cast<double>(*i);
    else if (auto d = n->value_exact<double>())
      v = *d;
    if (!v) return fail(fmt::format("[{}] {} must be a number", section, key));
    if (*v < min || *v > max) {
      return fail(fmt::format("[{}] {} = {} is outside [{}, {}]", section, key, *v, min, max));
    }
    out = static_cast<T>(*v);
    return true;
  }
};

}  // namespace

core::Result<Config> load_config(const std::string& path) {
  toml::table doc;
  try {
    doc = toml::parse_file(path);
  } catch (const toml::parse_error& e) {
    return Error(Errc::invalid_argument, fmt::format("config {}: {} (line {})", path,
                                                     e.description(), e.source().begin.line));
  }
  Config c;
  c.source = path;
  Reader r{path, fs::absolute(path).parent_path(), {}};
  static const std::set<std::string> kSections = {
      "image_server", "control_server", "auth", "client", "runs",    "dashboard",
      "devices",      "tasks",          "sim",  "scan",   "quality", "tls"};
  for (const auto& [k, v] : doc) {
    std::string key(k.str());
    if (!kSections.count(key))
      r.fail(fmt::format("unknown section [{}]", key));
    else if (!v.is_table())
      r.fail(fmt::format("[{}] must be a table", key));
  }
  if (!r.error.empty()) return Error(Errc::invalid_argument, r.error);

  if (auto* t = doc["auth"].as_table()) {
    r.check_keys(*t, "auth", {"credentials", "key_file", "key_id", "max_failures", "lockout_s"}) &&
        r.str(*t, "auth", "credentials", c.auth.credentials, true) &&
        r.str(*t, "auth", "key_file", c.auth.key_file, true) &&
        r.str(*t, "auth", "key_id", c.auth.key_id) &&
        r.num(*t, "auth", "max_failures", c.auth.max_failures, 1, 1000) &&
        r.num(*t, "auth", "lockout_s", c.auth.lockout_s, 0, 86400);
  }
  if (auto* t = doc["tls"].as_table()) {
    r.check_keys(*t, "tls", {"cert_file", "key_file", "ca_file", "server_name"}) &&
        r.str(*t, "tls", "cert_file", c.tls.cert_file, true) &&
        r.str(*t, "tls", "key_file", c.tls.key_file, true) &&
        r.str(*t, "tls", "ca_file", c.tls.ca_file, true) &&
        r.str(*t, "tls", "server_name", c.tls.server_name);
    if (r.error.empty() && c.tls.cert_file.empty() != c.tls.key_file.empty())
      r.fail("[tls] cert_file and key_file go together (both or neither)");
  }
  if (auto* t = doc["client"].as_table()) {
    r.check_keys(*t, "client",
                 {"server", "key_file", "key_id", "tls_ca_file", "tls_server_name"}) &&
        r.str(*t, "client", "server", c.client.server) &&
        r.str(*t, "client", "key_file", c.client.key_file, true) &&
        r.str(*t, "client", "key_id", c.client.key_id) &&
        r.str(*t, "client", "tls_ca_file", c.client.tls_ca_file, true) &&
        r.str(*t, "client", "tls_server_name", c.client.tls_server_name);
  }
  if (auto* t = doc["runs"].as_table()) {
    r.check_keys(*t, "runs", {"dir"}) && r.str(*t, "runs", "dir", c.runs.dir, true);
  }
  if (auto* t = doc["dashboard"].as_table()) {
    r.check_keys(*t, "dashboard", {"listen", "web_root"}) &&
        r.str(*t, "dashboard", "listen", c.dashboard.listen) &&
        r.str(*t, "dashboard", "web_root", c.dashboard.web_root, true);
  }
  if (auto* t = doc["quality"].as_table()) {
    r.check_keys(*t, "quality", {"min_structure_sigma", "min_snr_db"}) &&
        r.num(*t, "quality", "min_structure_sigma", c.quality.min_structure_sigma, 0, 1e6) &&
        r.num(*t, "quality", "min_snr_db", c.quality.min_snr_db, -100, 100);
  }
  if (auto* t = doc["devices"].as_table()) {
    constexpr auto hw_range = hw::kNv40OutputRange;
    constexpr double um_per_v = hw::kNv40UmPerV;
    const double hw_max_um = (hw_range.max_v - hw_range.min_v) * um_per_v;
    std::array<double, 3> min_um{}, max_um{};
    bool has_min_um = false, has_max_um = false;
    r.check_keys(
        *t, "devices",
        {"stage", "stage_port", "stage_min_v", "stage_max_v", "stage_min_um", "stage_max_um",
         "stage_max_step_v", "gripper", "manipulator", "manipulator_port"}) &&
        r.choice(*t, "devices", "stage", c.devices.stage, {"none", "nv40"}) &&
        r.str(*t, "devices", "stage_port", c.devices.stage_port) &&
        r.per_axis(*t, "devices", "stage_min_v", c.devices.stage_min_v, hw_range.min_v,
                   hw_range.max_v, "the NV 40/3's range (V)") &&
        r.per_axis(*t, "devices", "stage_max_v", c.devices.stage_max_v, hw_range.min_v,
                   hw_range.max_v, "the NV 40/3's range (V)") &&
        r.per_axis(*t, "devices", "stage_min_um", min_um, 0, hw_max_um, "the stage's travel (um)",
                   &has_min_um) &&
        r.per_axis(*t, "devices", "stage_max_um", max_um, 0, hw_max_um, "the stage's travel (um)",
                   &has_max_um) &&
        r.per_axis(*t, "devices", "stage_max_step_v", c.devices.stage_max_step_v, 0.001,
                   hw_range.max_step_v, "the driver's step bound (V)") &&
        r.choice(*t, "devices", "gripper", c.devices.gripper, {"none", "fake"}) &&
        r.choice(*t, "devices", "manipulator", c.devices.manipulator, {"none", "mm3a"}) &&
        r.str(*t, "devices", "manipulator_port", c.devices.manipulator_port);
    for (std::size_t a = 0; a < 3 && r.error.empty(); ++a) {
      auto& lo = c.devices.stage_min_v[a];
      auto& hi = c.devices.stage_max_v[a];
      if (has_min_um) lo = std::max(lo, hw_range.min_v + min_um[a] / um_per_v);
      if (has_max_um) hi = std::min(hi, hw_range.min_v + max_um[a] / um_per_v);
      if (!(lo < hi)) {
        r.fail(
            fmt::format("[devices] stage limits of axis {}: the lowest voltage {:.3f} V is not "
                        "below the highest "
                        "{:.3f} V (stage_min_v/stage_min_um against stage_max_v/stage_max_um)",
                        "xyz"[a], lo, hi));
      }
    }
    if (r.error.empty() && c.devices.stage == "nv40" && c.devices.stage_port.empty()) {
      r.fail("[devices] stage = 'nv40' needs stage_port (e.g. \"/dev/ttyUSB0\")");
    }
    if (r.error.empty() && c.devices.manipulator == "mm3a" && c.devices.manipulator_port.empty()) {
      r.fail("[devices] manipulator = 'mm3a' needs manipulator_port (e.g. \"/dev/ttyUSB1\")");
    }
  }
  if (auto* t = doc["tasks"].as_table()) {
    for (const auto& [task, node] : *t) {
      const toml::table* params = node.as_table();
      if (params == nullptr) {
        r.fail(fmt::format("[tasks.{}] must be a table", task.str()));
        break;
      }
      auto& out = c.task_defaults[std::string(task.str())];
      for (const auto& [pk, pv] : *params) {
        if (auto i = pv.value_exact<std::int64_t>())
          out[std::string(pk.str())] = *i;
        else if (auto d = pv.value_exact<double>())
          out[std::string(pk.str())] = *d;
        else if (auto b = pv.value_exact<bool>())
          out[std::string(pk.str())] = *b;
        else if (auto s = pv.value_exact<std::string>())
          out[std::string(pk.str())] = *s;
        else
          r.fail(fmt::format("[tasks.{}] {} must be a number, boolean or string", task.str(),
                             pk.str()));
      }
    }
  }
  if (!r.error.empty()) return Error(Errc::invalid_argument, r.error);
  return c;
}

}  // namespace semservo::auth
