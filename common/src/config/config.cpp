#include "semservo/config/config.hpp"

#include <algorithm>
#include <cctype>
#include <charconv>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <optional>
#include <sstream>
#include <stdexcept>

#include <fmt/format.h>
#include <toml++/toml.h>

#include "semservo/config/schema.hpp"
#include "semservo/hw/scan_controller.hpp"

namespace semservo::config {

using core::Errc;
using core::Error;
namespace fs = std::filesystem;

namespace {

/// A value read from a file or a flag, before it is checked against its key.
using Parsed = std::variant<bool, std::int64_t, double, std::string, Axes>;

core::Status invalid(std::string why) { return {Errc::invalid_argument, std::move(why)}; }

std::string key_path(std::string_view table, std::string_view key) {
  return fmt::format("{}.{}", table, key);
}

std::string_view type_name(const Key& k) {
  switch (k.type) {
    case Type::boolean:
      return "true or false";
    case Type::integer:
      return "an integer";
    case Type::number:
      return "a number";
    case Type::axes:
      return "a number or an array of 3 numbers (x, y, z)";
    case Type::endpoint:
      return "a \"HOST:PORT\" string";
    default:
      return "a string";
  }
}

/// "must be an integer in [1, 1024]": what a value of `k` has to be.
std::string expectation(const Key& k) {
  const std::string range = range_text(k);
  if (k.type == Type::choice || (!k.choices.empty())) return "one of " + range;
  return range.empty() ? std::string(type_name(k)) : fmt::format("{} in {}", type_name(k), range);
}

std::string unit_suffix(const Key& k) { return k.unit.empty() ? "" : " " + std::string(k.unit); }

std::optional<double> as_number(const toml::node& n) {
  if (auto i = n.value_exact<std::int64_t>()) return static_cast<double>(*i);
  if (auto d = n.value_exact<double>()) return *d;
  return std::nullopt;
}

std::string node_text(const toml::node& n) {
  std::ostringstream os;
  n.visit([&](const auto& v) { os << v; });
  return os.str();
}

/// The value of `n` as key `k` takes it, or an error naming key, value and what it must be.
core::Result<Parsed> from_node(const Key& k, const toml::node& n) {
  const auto wrong = [&] {
    return Error(Errc::invalid_argument, fmt::format("[{}] {} = {} must be {}", k.table, k.name,
                                                     node_text(n), expectation(k)));
  };
  switch (k.type) {
    case Type::boolean:
      if (auto b = n.value_exact<bool>()) return Parsed(*b);
      return wrong();
    case Type::integer:
      if (auto i = n.value_exact<std::int64_t>()) return Parsed(*i);
      return wrong();
    case Type::number:
      if (auto d = as_number(n)) return Parsed(*d);
      return wrong();
    case Type::axes: {
      if (auto d = as_number(n)) return Parsed(Axes{*d, *d, *d});
      const auto* a = n.as_array();
      if (a == nullptr) return wrong();
      if (a->size() != 3)
        return Error(Errc::invalid_argument,
                     fmt::format("[{}] {} must be one number or an array of 3 (x, y, z), got {} "
                                 "values",
                                 k.table, k.name, a->size()));
      Axes v{};
      for (std::size_t i = 0; i < 3; ++i) {
        auto x = as_number((*a)[i]);
        if (!x)
          return Error(Errc::invalid_argument,
                       fmt::format("[{}] {}[{}] must be a number", k.table, k.name, i));
        v[i] = *x;
      }
      return Parsed(v);
    }
    default:
      if (auto s = n.value_exact<std::string>()) return Parsed(*s);
      return wrong();
  }
}

/// The value of command-line `text` as key `k` takes it.
core::Result<Parsed> from_text(const Key& k, std::string_view text) {
  const auto wrong = [&] {
    return Error(Errc::invalid_argument,
                 fmt::format("[{}] {} = '{}' must be {}", k.table, k.name, text, expectation(k)));
  };
  const auto number = [&](std::string_view t) -> std::optional<double> {
    double d = 0;
    auto [p, ec] = std::from_chars(t.data(), t.data() + t.size(), d);
    if (t.empty() || ec != std::errc{} || p != t.data() + t.size()) return std::nullopt;
    return d;
  };
  switch (k.type) {
    case Type::boolean:
      if (text == "true" || text == "false") return Parsed(text == "true");
      return wrong();
    case Type::integer: {
      std::int64_t i = 0;
      auto [p, ec] = std::from_chars(text.data(), text.data() + text.size(), i);
      if (text.empty() || ec != std::errc{} || p != text.data() + text.size()) return wrong();
      return Parsed(i);
    }
    case Type::number:
      if (auto d = number(text)) return Parsed(*d);
      return wrong();
    case Type::axes: {
      if (auto d = number(text)) return Parsed(Axes{*d, *d, *d});
      Axes v{};
      std::size_t i = 0;
      for (std::string_view rest = text; i < 3; ++i) {
        const auto comma = rest.find(',');
        auto x = number(rest.substr(0, comma));
        if (!x || (i < 2) != (comma != std::string_view::npos)) return wrong();
        v[i] = *x;
        rest = comma == std::string_view::npos ? std::string_view() : rest.substr(comma + 1);
      }
      return Parsed(v);
    }
    default:
      return Parsed(std::string(text));
  }
}

/// The member of `k` in `c`, of type T.
template <class T>
T& member(const Key& k, Config& c) {
  return std::get<T& (*)(Config&)>(k.field)(c);
}

/// Checks `v` against the range or choices of `k`. A number at its built-in default always
/// passes, so a printed configuration loads back (min_snr_db = -inf is "no floor").
core::Status check(const Key& k, const Parsed& v) {
  const auto outside = [&](double x, std::string_view index) {
    return invalid(fmt::format("[{}] {}{} = {} is outside {}{}", k.table, k.name, index, x,
                               range_text(k), unit_suffix(k)));
  };
  if (k.type == Type::integer) {
    const auto i = std::get<std::int64_t>(v);
    if (!k.choices.empty()) {
      if (std::find(k.choices.begin(), k.choices.end(), std::to_string(i)) == k.choices.end())
        return invalid(fmt::format("[{}] {} = {} must be {}", k.table, k.name, i, expectation(k)));
    } else if (!(static_cast<double>(i) >= k.min && static_cast<double>(i) <= k.max)) {
      return outside(static_cast<double>(i), "");
    }
  } else if (k.type == Type::number) {
    Config defaults;
    const double x = std::get<double>(v);
    if (!(x >= k.min && x <= k.max) && x != member<double>(k, defaults)) return outside(x, "");
  } else if (k.type == Type::axes) {
    const auto& a = std::get<Axes>(v);
    const bool uniform = a[0] == a[1] && a[1] == a[2];
    for (std::size_t i = 0; i < 3; ++i)
      if (!(a[i] >= k.min && a[i] <= k.max))
        return outside(a[i], uniform ? "" : fmt::format("[{}]", i));
  } else if (k.type == Type::choice) {
    const auto& s = std::get<std::string>(v);
    if (std::find(k.choices.begin(), k.choices.end(), s) == k.choices.end())
      return invalid(
          fmt::format("[{}] {} = '{}' is not one of {}", k.table, k.name, s, range_text(k)));
  }
  return {};
}

/// `p` as a file in the config file's folder `base` ("~/" = $HOME); as given when base is empty.
std::string resolve_path(std::string p, const fs::path& base) {
  if (p.empty()) return p;
  if (p.rfind("~/", 0) == 0 && std::getenv("HOME") != nullptr)
    return (fs::path(std::getenv("HOME")) / p.substr(2)).string();
  if (!base.empty() && fs::path(p).is_relative()) return (base / p).lexically_normal().string();
  return p;
}

/// Checks `v` and stores it in the member of `k`, remembering where it came from.
core::Status assign(Config& c, const Key& k, Parsed v, std::string_view origin,
                    const fs::path& base) {
  if (auto st = check(k, v)) return st;
  if (k.type == Type::path) v = resolve_path(std::get<std::string>(std::move(v)), base);
  std::visit(
      [&](auto get) {
        auto& m = get(c);
        m = std::get<std::decay_t<decltype(m)>>(std::move(v));
      },
      k.field);
  c.origin[key_path(k.table, k.name)] = std::string(origin);
  return {};
}

core::Status read_schema_table(Config& c, std::string_view table, const toml::table& t,
                               const fs::path& base) {
  for (const auto& [name, node] : t) {
    const Key* k = find_key(table, name.str());
    if (k == nullptr)
      return invalid(fmt::format("[{}] unknown key '{}'{}", table, name.str(),
                                 did_you_mean(name.str(), key_names(table))));
    auto v = from_node(*k, node);
    if (!v) return v.error();
    if (auto st = assign(c, *k, std::move(*v), c.source, base)) return st;
  }
  return {};
}

core::Status read_scan(Config& c, const toml::table& t) {
  std::vector<std::string_view> names;
  for (const auto& p : hw::scan_param_specs()) names.push_back(p.name);
  for (const auto& [name, node] : t) {
    if (!hw::find_param_spec(name.str()))
      return invalid(fmt::format("[scan] {} is not a SEM parameter{}", name.str(),
                                 did_you_mean(name.str(), names)));
    auto d = node.value<double>();
    if (!d) return invalid(fmt::format("[scan] {} must be a number", name.str()));
    c.scan[std::string(name.str())] = *d;
  }
  return {};
}

core::Status read_tasks(Config& c, const toml::table& t) {
  for (const auto& [task, node] : t) {
    const toml::table* params = node.as_table();
    if (params == nullptr) return invalid(fmt::format("[tasks.{}] must be a table", task.str()));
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
        return invalid(
            fmt::format("[tasks.{}] {} must be a number, boolean or string", task.str(), pk.str()));
    }
  }
  return {};
}

/// The rules between keys of [tls] and [devices].
core::Status check_together(Config& c) {
  if (c.tls.cert_file.empty() != c.tls.key_file.empty())
    return invalid("[tls] cert_file and key_file go together (both or neither)");
  auto& d = c.devices;
  const Config::Devices defaults;
  constexpr auto range = hw::kNv40OutputRange;
  for (std::size_t a = 0; a < 3; ++a) {
    // Narrow only with a limit in um that was set: the default is the whole travel.
    if (d.stage_min_um != defaults.stage_min_um)
      d.stage_min_v[a] =
          std::max(d.stage_min_v[a], range.min_v + d.stage_min_um[a] / hw::kNv40UmPerV);
    if (d.stage_max_um != defaults.stage_max_um)
      d.stage_max_v[a] =
          std::min(d.stage_max_v[a], range.min_v + d.stage_max_um[a] / hw::kNv40UmPerV);
    if (!(d.stage_min_v[a] < d.stage_max_v[a]))
      return invalid(fmt::format(
          "[devices] stage limits of axis {}: the lowest voltage {:.3f} V is not below the "
          "highest {:.3f} V (stage_min_v/stage_min_um against stage_max_v/stage_max_um)",
          "xyz"[a], d.stage_min_v[a], d.stage_max_v[a]));
  }
  if (d.stage == "nv40" && d.stage_port.empty())
    return invalid("[devices] stage = 'nv40' needs stage_port (e.g. \"/dev/ttyUSB0\")");
  if (d.manipulator == "mm3a" && d.manipulator_port.empty())
    return invalid("[devices] manipulator = 'mm3a' needs manipulator_port (e.g. \"/dev/ttyUSB1\")");
  if (d.gripper == "serial-daq" && d.gripper_port.empty())
    return invalid(
        "[devices] gripper = 'serial-daq' needs gripper_port (e.g. the image server's "
        "fake-devices \"daq\" path)");
  return {};
}

core::Status read_document(Config& c, const toml::table& doc) {
  const auto tables = table_names();
  for (const auto& [name, node] : doc) {
    const std::string_view t = name.str();
    if (std::find(tables.begin(), tables.end(), t) == tables.end())
      return invalid(fmt::format("unknown section [{}]{}", t, did_you_mean(t, tables)));
    const toml::table* table = node.as_table();
    if (table == nullptr) return invalid(fmt::format("[{}] must be a table", t));
    core::Status st;
    if (t == "scan") {
      st = read_scan(c, *table);
    } else if (t == "tasks") {
      st = read_tasks(c, *table);
    } else if (t == "sim") {
      toml::table wrapped;
      wrapped.insert("sim", *table);
      std::ostringstream os;
      os << wrapped;
      c.sim_toml = os.str();
    } else {
      st = read_schema_table(c, t, *table, fs::absolute(c.source).parent_path());
    }
    if (st) return st;
  }
  return check_together(c);
}

/// A float as TOML reads it back exactly (shortest round-trip digits, always a float).
std::string number_text(double v) {
  if (std::isinf(v)) return v < 0 ? "-inf" : "inf";
  std::string s = fmt::format("{}", v);
  if (s.find_first_of(".en") == std::string::npos) s += ".0";
  return s;
}

/// A TOML basic string: quotes, backslashes and control characters escaped.
std::string toml_quoted(std::string_view s) {
  std::string out = "\"";
  for (char ch : s) {
    const auto u = static_cast<unsigned char>(ch);
    if (ch == '"' || ch == '\\')
      out += {'\\', ch};
    else if (u < 0x20 || u == 0x7f)
      out += fmt::format("\\u{:04X}", u);
    else
      out += ch;
  }
  return out + "\"";
}

std::string toml_text(bool v) { return v ? "true" : "false"; }
std::string toml_text(std::int64_t v) { return std::to_string(v); }
std::string toml_text(double v) { return number_text(v); }
std::string toml_text(const std::string& v) { return toml_quoted(v); }
std::string toml_text(const Axes& v) {
  if (v[0] == v[1] && v[1] == v[2]) return number_text(v[0]);
  return fmt::format("[{}, {}, {}]", number_text(v[0]), number_text(v[1]), number_text(v[2]));
}

/// A TOML key as written: bare when it can be, else quoted.
std::string quoted_if_needed(std::string_view k) {
  const bool bare = !k.empty() && std::all_of(k.begin(), k.end(), [](char ch) {
    return std::isalnum(static_cast<unsigned char>(ch)) || ch == '_' || ch == '-';
  });
  return bare ? std::string(k) : toml_quoted(k);
}

/// "# doc (unit; range)" above a key.
std::string comment(const Key& k) {
  std::string detail(k.unit);
  const std::string range = range_text(k);
  if (!range.empty()) detail += (detail.empty() ? "" : "; ") + range;
  return detail.empty() ? fmt::format("# {}\n", k.doc) : fmt::format("# {} ({})\n", k.doc, detail);
}

}  // namespace

std::string value_text(const Key& k, const Config& c) {
  return std::visit([&](auto get) { return toml_text(get(const_cast<Config&>(c))); }, k.field);
}

std::string Config::origin_of(std::string_view table, std::string_view key) const {
  auto it = origin.find(key_path(table, key));
  return it == origin.end() ? "default" : it->second;
}

std::string Config::where(std::string_view table, std::string_view key) const {
  const std::string o = origin_of(table, key);
  if (o.rfind("--", 0) == 0) return o;
  return fmt::format("{}: [{}] {}", o, table, key);
}

core::Result<Config> load_config(const std::string& path) {
  toml::table doc;
  try {
    doc = toml::parse_file(path);
  } catch (const toml::parse_error& e) {
    return Error(Errc::invalid_argument,
                 fmt::format("{}: {} (line {})", path, e.description(), e.source().begin.line));
  }
  Config c;
  c.source = path;
  if (auto st = read_document(c, doc)) return Error(st.code, path + ": " + st.message());
  return c;
}

core::Result<Config> load_config_or_defaults(const std::string& path) {
  if (path.empty()) return Config{};
  return load_config(path);
}

core::Status set_value(Config& c, std::string_view table, std::string_view key,
                       std::string_view text, std::string_view origin) {
  const Key* k = find_key(table, key);
  if (k == nullptr) return invalid(fmt::format("{}: unknown key [{}] {}", origin, table, key));
  auto v = from_text(*k, text);
  if (!v) return Error(v.error().code, fmt::format("{}: {}", origin, v.error().message()));
  if (auto st = assign(c, *k, std::move(*v), origin, {}))
    return Error(st.code, fmt::format("{}: {}", origin, st.message()));
  return {};
}

core::Status set_scan_value(Config& c, const std::string& kv) {
  const auto eq = kv.find('=');
  try {
    if (eq == std::string::npos) throw std::invalid_argument("no '='");
    c.scan[kv.substr(0, eq)] = std::stod(kv.substr(eq + 1));
  } catch (const std::exception&) {
    return invalid(fmt::format("--set {}: expected NAME=NUMBER", kv));
  }
  return {};
}

std::string print_config(const Config& c) {
  std::string out = fmt::format(
      "# semservo configuration: the defaults{}, then the command line; reference: "
      "docs/configuration.md\n",
      c.source.empty() ? "" : ", then " + c.source);
  Config shown = c;  // paths as the daemon sees them, from its working folder
  for (const auto& k : schema()) {
    if (k.type != Type::path) continue;
    auto& p = member<std::string>(k, shown);
    if (!p.empty()) p = fs::absolute(p).lexically_normal().string();
  }
  std::string_view table;
  for (const auto& k : schema()) {
    if (k.table != table) {
      table = k.table;
      out += fmt::format("\n[{}]\n", table);
    }
    out += comment(k);
    const std::string origin = c.origin_of(k.table, k.name);
    out += fmt::format("{} = {}{}\n", k.name, value_text(k, shown),
                       origin == "default" ? "" : "  # from " + origin);
  }
  for (const auto& t : open_tables()) {
    out += fmt::format("\n# [{}]: {}\n", t.name, t.doc);
    if (t.name == "scan") {
      out += "[scan]\n";
      for (const auto& [name, v] : c.scan) out += fmt::format("{} = {}\n", name, number_text(v));
    } else if (t.name == "tasks") {
      for (const auto& [task, params] : c.task_defaults) {
        out += fmt::format("[tasks.{}]\n", quoted_if_needed(task));
        for (const auto& [name, v] : params)
          out += fmt::format("{} = {}\n", quoted_if_needed(name),
                             std::visit([](const auto& x) { return toml_text(x); }, v));
      }
    } else if (!c.sim_toml.empty()) {
      out += c.sim_toml + "\n";
    }
  }
  return out;
}

std::string reference_markdown() {
  std::string out =
      "# Configuration reference\n\n"
      "<!-- Generated from the key schema (common/src/config/schema.cpp) by "
      "config::reference_markdown();\n"
      "     tests/unit/config/test_config.cpp fails when this file differs. To regenerate:\n"
      "     SEMSERVO_WRITE_DOCS=1 build/tests/unit/config/test_config \"*reference*\" -->\n\n"
      "One TOML file can serve both daemons and the CLI (`--config FILE.toml`); each reads the "
      "tables it needs. Command-line options override the file, the file overrides the "
      "defaults, and `--print-config` (`semservo-image-server`, `semservo-control-server`, "
      "`semservo`) prints the result as TOML, every key with its unit, range and doc, and "
      "exits. An unknown table or key stops the program with an error naming the file, the "
      "table and the nearest valid key; a value of the wrong type or out of range names the key, "
      "the value and the range. Relative paths are resolved against the file's folder, `~/` "
      "against `$HOME`.\n";
  std::string_view table;
  for (const auto& k : schema()) {
    if (k.table != table) {
      table = k.table;
      out += fmt::format(
          "\n## [{}]\n\n| key | type | unit | range | default | what "
          "|\n|---|---|---|---|---|---|\n",
          table);
    }
    static constexpr std::string_view kTypes[] = {"boolean", "integer", "number",   "string",
                                                  "path",    "choice",  "endpoint", "axes"};
    std::string doc(k.doc);
    for (std::size_t i = doc.find('|'); i != std::string::npos; i = doc.find('|', i + 2))
      doc.replace(i, 1, "\\|");
    out += fmt::format("| `{}` | {} | {} | {} | `{}` | {} |\n", k.name,
                       kTypes[static_cast<int>(k.type)], k.unit, range_text(k),
                       value_text(k, Config{}), doc);
  }
  out += "\n## Tables with their own rules\n\n";
  for (const auto& t : open_tables()) out += fmt::format("- `[{}]`: {}\n", t.name, t.doc);
  out +=
      "\n`axes` keys take one number for every stage axis or an array of three (x, y, z). An "
      "`endpoint` is \"HOST:PORT\", checked by the daemon that listens or connects.\n";
  return out;
}

}  // namespace semservo::config
