#pragma once
/// Typed task parameters: each task declares its parameters (type, default, range, unit); a
/// request's values are checked against them before the task starts.
#include <cstdint>
#include <limits>
#include <map>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"
#include "semservo/runs/param_value.hpp"
#include "semservo/v1/params.pb.h"

namespace semservo::tasks {

enum class ParamType { number, integer, flag, text };
std::string_view type_name(ParamType t);

using ParamValue = runs::ParamValue;

/// One declared parameter.
struct ParamSpec {
  std::string name;
  ParamType type = ParamType::number;
  ParamValue default_value = 0.0;
  std::string unit;
  std::string description;
  double min = -std::numeric_limits<double>::infinity();  ///< number and integer only
  double max = std::numeric_limits<double>::infinity();
  std::vector<std::string> choices;  ///< text only; empty = any
};

/// Shorthands for declaring parameters. A number parameter whose default is NaN is optional:
/// NaN then means "not given".
ParamSpec number_param(std::string name, double def, double min, double max, std::string unit,
                       std::string description);
ParamSpec integer_param(std::string name, std::int64_t def, std::int64_t min, std::int64_t max,
                        std::string unit, std::string description);
ParamSpec flag_param(std::string name, bool def, std::string description);
ParamSpec text_param(std::string name, std::string def, std::vector<std::string> choices,
                     std::string description);

/// The resolved parameters of one run: every declared name has a value of its declared type.
class Params {
 public:
  double number(std::string_view name) const;  ///< number or integer parameters
  std::int64_t integer(std::string_view name) const;
  bool flag(std::string_view name) const;
  const std::string& text(std::string_view name) const;
  bool has(std::string_view name) const { return values_.count(std::string(name)) > 0; }
  const std::map<std::string, ParamValue>& values() const { return values_; }
  nlohmann::json to_json() const;

  void set(std::string name, ParamValue v) { values_[std::move(name)] = std::move(v); }

 private:
  const ParamValue& at(std::string_view name) const;
  std::map<std::string, ParamValue> values_;
};

/// Checks `given` against `specs`: unknown names, wrong types and out-of-range values are
/// invalid_argument errors naming the task, parameter, value and what is allowed. Missing values
/// come from `config_defaults` (the TOML [tasks.NAME] table), then from the spec.
core::Result<Params> resolve_params(std::string_view task, const std::vector<ParamSpec>& specs,
                                    const std::map<std::string, ParamValue>& given,
                                    const std::map<std::string, ParamValue>& config_defaults = {});

ParamValue from_proto(const semservo::v1::Value& v);
void to_proto(const ParamValue& v, semservo::v1::Value& out);
using runs::guess_value;  ///< "k=v" text typed as it looks (semservo::runs, shared with the CLI)
std::string to_string(const ParamValue& v);
nlohmann::json to_json(const ParamValue& v);

}  // namespace semservo::tasks
