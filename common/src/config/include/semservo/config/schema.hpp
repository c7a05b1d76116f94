#pragma once
/// The key schema of the configuration: one entry per key, bound to its member of
/// config::Config, so parsing, defaults, checks, --print-config and docs/configuration.md all
/// come from one list.
#include <cstddef>
#include <limits>
#include <span>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "semservo/config/config.hpp"

namespace semservo::config {

enum class Type {
  boolean,
  integer,
  number,
  text,      ///< any string
  path,      ///< a file or folder; relative to the config file's folder, "~/" = $HOME
  choice,    ///< one of `choices`
  endpoint,  ///< "HOST:PORT" (checked by the daemon that listens or connects)
  axes,      ///< one number for every stage axis or an array of three (x, y, z)
};

/// The member of Config a key reads and writes.
using Field = std::variant<bool& (*)(Config&), std::int64_t& (*)(Config&), double& (*)(Config&),
                           std::string& (*)(Config&), Axes& (*)(Config&)>;

struct Key {
  std::string_view table;
  std::string_view name;
  Type type;
  Field field;
  std::string_view unit{};                                ///< "" when the key has none
  double min = -std::numeric_limits<double>::infinity();  ///< integer, number, axes
  double max = std::numeric_limits<double>::infinity();
  std::vector<std::string_view> choices{};  ///< choice, or the few valid values of an integer
  std::string_view doc{};                   ///< one line
};

/// The range or the choices, as errors and comments show them ("[1, 1024]", "8 or 16").
std::string range_text(const Key& k);
/// The key's value in `c` as TOML text; its built-in default is value_text(k, Config{}).
std::string value_text(const Key& k, const Config& c);
/// The names of the keys of `table` (candidates for did_you_mean).
std::vector<std::string_view> key_names(std::string_view table);
/// Every table name, the schema's and the open ones.
std::vector<std::string_view> table_names();

/// A table whose keys are not fixed: the owner named in `doc` checks them.
struct OpenTable {
  std::string_view name;
  std::string_view doc;
};

/// Every key, in the order files, --print-config and the reference show them.
std::span<const Key> schema();
/// Tables with their own rules ([scan], [tasks.NAME], [sim]).
std::span<const OpenTable> open_tables();
/// The key `table`.`name`, or null.
const Key* find_key(std::string_view table, std::string_view name);

/// Levenshtein distance between two words.
std::size_t edit_distance(std::string_view a, std::string_view b);
/// The candidate nearest to `word`, or "" when none is close enough to be a typo of it.
std::string_view nearest(std::string_view word, std::span<const std::string_view> candidates);
/// " (did you mean 'X'?)" for the nearest candidate, or "".
std::string did_you_mean(std::string_view word, std::span<const std::string_view> candidates);

}  // namespace semservo::config
