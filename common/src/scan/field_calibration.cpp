#include <fmt/format.h>
#include <toml++/toml.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <iterator>
#include <stdexcept>

#include "semservo/scan/scan_plan.hpp"

namespace semservo::scan {
namespace {

using core::Errc;
using core::Error;

constexpr const char* kWhat = "field calibration";

Error bad(const std::string& why) {
  return Error(Errc::invalid_argument, fmt::format("{}: {}", kWhat, why));
}

/// Reads number `key` of row `i` (1-based in messages, as a user counts [[row]] tables).
core::Status number(const toml::table& t, std::size_t i, const char* key, bool required,
                    double& out) {
  const toml::node* n = t.get(key);
  if (!n) {
    if (required) return bad(fmt::format("row {}: key '{}' is missing", i + 1, key));
    return {};
  }
  const auto v = n->value<double>();
  if (!v || !n->is_number())
    return bad(fmt::format("row {}: key '{}' must be a number", i + 1, key));
  if (!std::isfinite(*v))
    return bad(fmt::format("row {}: key '{}' = {} is not finite", i + 1, key, *v));
  out = *v;
  return {};
}

core::Status parse_row(const toml::table& t, std::size_t i, FieldCalibration::Row& row) {
  for (const auto& [k, v] : t) {
    const std::string_view key = k.str();
    if (key != "magnification" && key != "centre_x_v" && key != "centre_y_v" && key != "half_x_v" &&
        key != "half_y_v")
      return bad(fmt::format(
          "row {}: unknown key '{}' (magnification, centre_x_v, centre_y_v, half_x_v, half_y_v)",
          i + 1, key));
  }
  FieldVolts& f = row.volts;
  f = FieldVolts{};
  if (auto st = number(t, i, "magnification", true, row.magnification)) return st;
  if (auto st = number(t, i, "centre_x_v", false, f.centre_x_v)) return st;
  if (auto st = number(t, i, "centre_y_v", false, f.centre_y_v)) return st;
  if (auto st = number(t, i, "half_x_v", true, f.half_x_v)) return st;
  if (auto st = number(t, i, "half_y_v", true, f.half_y_v)) return st;
  if (row.magnification <= 0)
    return bad(fmt::format("row {}: magnification {} must be > 0", i + 1, row.magnification));
  if (f.half_x_v == 0 || f.half_y_v == 0)
    return bad(fmt::format("row {}: half_x_v and half_y_v must not be 0 (the field would not move)",
                           i + 1));
  return {};
}

/// The shortest text that reads back as the same double ("{}"), as a TOML float (with ".0"
/// when it would read as an integer, which keeps -0.0 too).
std::string toml_float(double v) {
  std::string t = fmt::format("{}", v);
  if (t.find_first_of(".en") == std::string::npos) t += ".0";
  return t;
}

}  // namespace

core::Result<FieldCalibration> FieldCalibration::from_toml_string(std::string_view text) {
  toml::table doc;
  try {
    doc = toml::parse(text);
  } catch (const toml::parse_error& e) {
    return bad(fmt::format("TOML error at line {}: {}", e.source().begin.line, e.description()));
  }
  for (const auto& [k, v] : doc)
    if (k.str() != "row")
      return bad(fmt::format("unknown top-level key '{}' (only [[row]] tables)", k.str()));
  const toml::array* rows = doc.get_as<toml::array>("row");
  if (!rows || rows->empty()) return bad("no [[row]] table: at least one row is needed");
  FieldCalibration cal;
  for (std::size_t i = 0; i < rows->size(); ++i) {
    const toml::table* t = rows->get(i)->as_table();
    if (!t) return bad(fmt::format("row {} is not a table", i + 1));
    Row r{};
    if (auto st = parse_row(*t, i, r)) return st;
    cal.rows.push_back(r);
  }
  std::stable_sort(cal.rows.begin(), cal.rows.end(),
                   [](const Row& a, const Row& b) { return a.magnification < b.magnification; });
  for (std::size_t i = 1; i < cal.rows.size(); ++i)
    if (cal.rows[i].magnification == cal.rows[i - 1].magnification)
      return bad(fmt::format("two rows at magnification {}", cal.rows[i].magnification));
  return cal;
}

core::Result<FieldCalibration> FieldCalibration::from_toml_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Error(Errc::not_found, fmt::format("{}: cannot open '{}'", kWhat, path));
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  auto r = from_toml_string(text);
  if (!r) return Error(r.error().code, path + ": " + r.error().message());
  return r;
}

FieldCalibration FieldCalibration::uniform(FieldVolts v) {
  FieldCalibration c;
  c.rows.push_back(Row{1.0, v});
  return c;
}

FieldVolts FieldCalibration::at(double magnification) const {
  if (rows.empty()) throw std::invalid_argument("field calibration: no rows");
  if (!(magnification > 0) || !std::isfinite(magnification))
    throw std::invalid_argument(
        fmt::format("field calibration: magnification {} must be > 0", magnification));
  if (magnification <= rows.front().magnification) return rows.front().volts;
  if (magnification >= rows.back().magnification) return rows.back().volts;
  const auto hi = std::upper_bound(rows.begin(), rows.end(), magnification,
                                   [](double m, const Row& r) { return m < r.magnification; });
  const Row& a = *(hi - 1);
  const Row& b = *hi;
  const double t =
      std::log(magnification / a.magnification) / std::log(b.magnification / a.magnification);
  auto mix = [t](double u, double v) { return u + t * (v - u); };
  return {mix(a.volts.centre_x_v, b.volts.centre_x_v), mix(a.volts.centre_y_v, b.volts.centre_y_v),
          mix(a.volts.half_x_v, b.volts.half_x_v), mix(a.volts.half_y_v, b.volts.half_y_v)};
}

std::string FieldCalibration::to_toml() const {
  std::string out =
      "# semservo field calibration: deflection volts of the full field per magnification\n";
  for (const Row& r : rows)
    out += fmt::format(
        "\n[[row]]\nmagnification = {}\ncentre_x_v = {}\ncentre_y_v = {}\nhalf_x_v = {}\n"
        "half_y_v = {}\n",
        toml_float(r.magnification), toml_float(r.volts.centre_x_v), toml_float(r.volts.centre_y_v),
        toml_float(r.volts.half_x_v), toml_float(r.volts.half_y_v));
  return out;
}

}  // namespace semservo::scan
