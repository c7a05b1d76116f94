#include "semservo/tasks/params.hpp"

#include <cmath>

#include <fmt/format.h>

namespace semservo::tasks {

using core::Errc;
using core::Error;

std::string_view type_name(ParamType t) {
  switch (t) {
    case ParamType::number:
      return "number";
    case ParamType::integer:
      return "integer";
    case ParamType::flag:
      return "flag";
    case ParamType::text:
      return "text";
  }
  return "?";
}

ParamSpec number_param(std::string name, double def, double min, double max, std::string unit,
                       std::string description) {
  return {std::move(name),
          ParamType::number,
          def,
          std::move(unit),
          std::move(description),
          min,
          max,
          {}};
}
ParamSpec integer_param(std::string name, std::int64_t def, std::int64_t min, std::int64_t max,
                        std::string unit, std::string description) {
  return {std::move(name),
          ParamType::integer,
          def,
          std::move(unit),
          std::move(description),
          static_cast<double>(min),
          static_cast<double>(max),
          {}};
}
ParamSpec flag_param(std::string name, bool def, std::string description) {
  ParamSpec s{std::move(name), ParamType::flag, def, "", std::move(description)};
  return s;
}
ParamSpec text_param(std::string name, std::string def, std::vector<std::string> choices,
                     std::string description) {
  ParamSpec s{std::move(name), ParamType::text, std::move(def), "", std::move(description)};
  s.choices = std::move(choices);
  return s;
}

const ParamValue& Params::at(std::string_view name) const {
  auto it = values_.find(std::string(name));
  if (it == values_.end()) throw std::invalid_argument(fmt::format("no parameter '{}'", name));
  return it->second;
}

double Params::number(std::string_view name) const {
  const auto& v = at(name);
  if (auto* d = std::get_if<double>(&v)) return *d;
  if (auto* i = std::get_if<std::int64_t>(&v)) return static_cast<double>(*i);
  throw std::invalid_argument(fmt::format("parameter '{}' is not a number", name));
}
std::int64_t Params::integer(std::string_view name) const {
  if (auto* i = std::get_if<std::int64_t>(&at(name))) return *i;
  throw std::invalid_argument(fmt::format("parameter '{}' is not an integer", name));
}
bool Params::flag(std::string_view name) const {
  if (auto* b = std::get_if<bool>(&at(name))) return *b;
  throw std::invalid_argument(fmt::format("parameter '{}' is not a flag", name));
}
const std::string& Params::text(std::string_view name) const {
  if (auto* s = std::get_if<std::string>(&at(name))) return *s;
  throw std::invalid_argument(fmt::format("parameter '{}' is not text", name));
}

nlohmann::json to_json(const ParamValue& v) {
  return std::visit([](const auto& x) { return nlohmann::json(x); }, v);
}

nlohmann::json Params::to_json() const {
  nlohmann::json j = nlohmann::json::object();
  for (const auto& [k, v] : values_) j[k] = tasks::to_json(v);
  return j;
}

std::string to_string(const ParamValue& v) {
  struct V {
    std::string operator()(double d) const { return fmt::format("{}", d); }
    std::string operator()(std::int64_t i) const { return std::to_string(i); }
    std::string operator()(bool b) const { return b ? "true" : "false"; }
    std::string operator()(const std::string& s) const { return s; }
  };
  return std::visit(V{}, v);
}

ParamValue from_proto(const semservo::v1::Value& v) {
  switch (v.kind_case()) {
    case semservo::v1::Value::kNumber:
      return v.number();
    case semservo::v1::Value::kInteger:
      return static_cast<std::int64_t>(v.integer());
    case semservo::v1::Value::kFlag:
      return v.flag();
    case semservo::v1::Value::kText:
      return v.text();
    default:
      break;
  }
  return std::string{};
}

void to_proto(const ParamValue& v, semservo::v1::Value& out) {
  struct V {
    semservo::v1::Value& o;
    void operator()(double d) const { o.set_number(d); }
    void operator()(std::int64_t i) const { o.set_integer(i); }
    void operator()(bool b) const { o.set_flag(b); }
    void operator()(const std::string& s) const { o.set_text(s); }
  };
  std::visit(V{out}, v);
}

namespace {

/// Converts a value to the spec's type where that loses nothing; nullopt otherwise.
std::optional<ParamValue> coerce(const ParamSpec& spec, const ParamValue& v) {
  switch (spec.type) {
    case ParamType::number:
      if (auto* d = std::get_if<double>(&v)) return *d;
      if (auto* i = std::get_if<std::int64_t>(&v)) return static_cast<double>(*i);
      if (auto* s = std::get_if<std::string>(&v)) {
        auto g = guess_value(*s);
        if (!std::holds_alternative<std::string>(g) && !std::holds_alternative<bool>(g))
          return coerce(spec, g);
      }
      return std::nullopt;
    case ParamType::integer:
      if (auto* i = std::get_if<std::int64_t>(&v)) return *i;
      if (auto* d = std::get_if<double>(&v)) {
        if (std::isfinite(*d) && std::floor(*d) == *d && std::fabs(*d) < 9e15)
          return static_cast<std::int64_t>(*d);
      }
      if (auto* s = std::get_if<std::string>(&v)) {
        auto g = guess_value(*s);
        if (!std::holds_alternative<std::string>(g) && !std::holds_alternative<bool>(g))
          return coerce(spec, g);
      }
      return std::nullopt;
    case ParamType::flag:
      if (auto* b = std::get_if<bool>(&v)) return *b;
      if (auto* i = std::get_if<std::int64_t>(&v); i && (*i == 0 || *i == 1)) return *i == 1;
      if (auto* s = std::get_if<std::string>(&v)) {
        auto g = guess_value(*s);
        if (std::holds_alternative<bool>(g)) return g;
      }
      return std::nullopt;
    case ParamType::text:
      if (auto* s = std::get_if<std::string>(&v)) return *s;
      return to_string(v);
  }
  return std::nullopt;
}

}  // namespace

core::Result<Params> resolve_params(std::string_view task, const std::vector<ParamSpec>& specs,
                                    const std::map<std::string, ParamValue>& given,
                                    const std::map<std::string, ParamValue>& config_defaults) {
  auto known = [&] {
    std::string s;
    for (const auto& p : specs) s += (s.empty() ? "" : ", ") + p.name;
    return s.empty() ? std::string("none") : s;
  };
  for (const auto& [k, v] : given) {
    bool found = false;
    for (const auto& p : specs) found = found || p.name == k;
    if (!found) {
      return Error(Errc::invalid_argument,
                   fmt::format("task {} has no parameter '{}' (parameters: {})", task, k, known()));
    }
  }
  Params out;
  for (const auto& spec : specs) {
    const ParamValue* src = &spec.default_value;
    const char* origin = "default";
    if (auto it = config_defaults.find(spec.name); it != config_defaults.end()) {
      src = &it->second;
      origin = "config default";
    }
    if (auto it = given.find(spec.name); it != given.end()) {
      src = &it->second;
      origin = "value";
    }
    auto v = coerce(spec, *src);
    if (!v) {
      return Error(Errc::invalid_argument,
                   fmt::format("task {}: {} '{}' for parameter {} is not a {}", task, origin,
                               to_string(*src), spec.name, type_name(spec.type)));
    }
    if (spec.type == ParamType::number || spec.type == ParamType::integer) {
      double x = spec.type == ParamType::number ? std::get<double>(*v)
                                                : static_cast<double>(std::get<std::int64_t>(*v));
      const bool unset_ok = spec.type == ParamType::number && std::isnan(x) &&
                            std::holds_alternative<double>(spec.default_value) &&
                            std::isnan(std::get<double>(spec.default_value));
      if (!unset_ok && (!std::isfinite(x) || x < spec.min || x > spec.max)) {
        return Error(Errc::out_of_range,
                     fmt::format("task {}: parameter {} = {}{} is outside [{}, {}]{}", task,
                                 spec.name, to_string(*v), spec.unit.empty() ? "" : " " + spec.unit,
                                 spec.min, spec.max, spec.unit.empty() ? "" : " " + spec.unit));
      }
    }
    if (spec.type == ParamType::text && !spec.choices.empty()) {
      const auto& s = std::get<std::string>(*v);
      bool ok = false;
      std::string list;
      for (const auto& c : spec.choices) {
        ok = ok || c == s;
        list += (list.empty() ? "" : ", ") + c;
      }
      if (!ok) {
        return Error(Errc::invalid_argument,
                     fmt::format("task {}: parameter {} = '{}' is not one of: {}", task, spec.name,
                                 s, list));
      }
    }
    out.set(spec.name, std::move(*v));
  }
  return out;
}

}  // namespace semservo::tasks
