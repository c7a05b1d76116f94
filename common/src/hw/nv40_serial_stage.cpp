#include "semservo/hw/nv40_serial_stage.hpp"

#include "semservo/hw/serial_exchange.hpp"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <optional>
#include <vector>

#include <fmt/format.h>

namespace semservo::hw {
namespace {

using core::Errc;
using core::Error;

constexpr std::string_view kPrompt = "NV403CL>";

/// Strips the optional prompt and surrounding whitespace (some firmware ends replies CR LF).
std::string clean_reply(std::string s) {
  auto is_space = [](unsigned char c) { return c == '\n' || c == '\r' || c == ' ' || c == '\t'; };
  while (!s.empty() && is_space(static_cast<unsigned char>(s.front()))) s.erase(s.begin());
  while (!s.empty() && is_space(static_cast<unsigned char>(s.back()))) s.pop_back();
  while (s.rfind(kPrompt, 0) == 0) s.erase(0, kPrompt.size());
  return s;
}

std::optional<double> parse_number(std::string_view s) {
  if (s.empty()) return std::nullopt;
  if (s.front() == '+') s.remove_prefix(1);
  double v = 0;
  auto [p, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (ec != std::errc() || p != s.data() + s.size() || !std::isfinite(v)) return std::nullopt;
  return v;
}

std::vector<std::string_view> split(std::string_view s, char sep) {
  std::vector<std::string_view> out;
  std::size_t start = 0;
  for (;;) {
    auto pos = s.find(sep, start);
    out.push_back(
        s.substr(start, pos == std::string_view::npos ? std::string_view::npos : pos - start));
    if (pos == std::string_view::npos) break;
    start = pos + 1;
  }
  return out;
}

std::string format_milli(long milli) {
  const char* sign = milli < 0 ? "-" : "";
  const long a = std::labs(milli);
  return fmt::format("{}{}.{:03d}", sign, a / 1000, a % 1000);
}

}  // namespace

Nv40SerialStage::Nv40SerialStage(std::unique_ptr<SerialLine> line, Nv40Config config)
    : SerialDeviceDriver(std::move(line)), config_(std::move(config)) {
  config_.axis_count = std::clamp(config_.axis_count, 1, 3);
  const auto& hw = config_.hardware;
  for (auto& lim : config_.limits) {
    lim.min_v = std::clamp(lim.min_v, hw.min_v, hw.max_v);
    lim.max_v = std::clamp(lim.max_v, lim.min_v, hw.max_v);
  }
}

Nv40SerialStage::~Nv40SerialStage() { disconnect(); }

std::string Nv40SerialStage::name() const { return "NV40/3 on " + line_->path(); }

core::Status Nv40SerialStage::check_axis(int axis) const {
  if (axis < 0 || axis >= config_.axis_count)
    return error(Errc::invalid_argument,
                 fmt::format("axis {} does not exist (axes 0..{})", axis, config_.axis_count - 1));
  return {};
}

core::Status Nv40SerialStage::send(const std::string& command) {
  if (on_command) on_command(command);
  if (auto st = line_->write(command + "\r", config_.reply_timeout); st) {
    if (st.code == make_error_code(Errc::timeout))
      return error(Errc::timeout, fmt::format("could not send '{}' within {} ms (flow control "
                                              "held?)",
                                              command, config_.reply_timeout.count()));
    return error(Errc::unavailable, fmt::format("sending '{}' failed: {}", command, st.message()));
  }
  return {};
}

core::Result<std::string> Nv40SerialStage::query(const std::string& command, bool retry) {
  const SerialExchange ex{name(), '\r', &clean_reply, config_.reply_timeout};
  return serial_query(
      *line_, ex, command, [&] { return send(command); },
      retry ? 1 + std::max(0, config_.read_retries) : 1);
}

core::Status Nv40SerialStage::check_device_error(const std::string& after) {
  auto reply = query("ERR?", true);
  if (!reply) return reply.error();
  const std::string& r = reply.value();
  const std::string_view prefix = "ERROR,\"";
  if (r.rfind(prefix, 0) != 0 || r.size() < prefix.size() + 1 || r.back() != '"')
    return error(Errc::protocol_error,
                 fmt::format("cannot parse reply '{}' to 'ERR?' after '{}' (expected "
                             "ERROR,\"<text>\")",
                             printable(r), after));
  std::string text = r.substr(prefix.size(), r.size() - prefix.size() - 1);
  if (text == "OK. No error." || text.rfind("OK", 0) == 0) return {};
  return error(Errc::failed_precondition,
               fmt::format("the amplifier reported \"{}\" after '{}'", text, after));
}

core::Result<double> Nv40SerialStage::read_channel(int axis) {
  const std::string cmd = fmt::format("rk,{}", axis);
  auto reply = query(cmd, true);
  if (!reply) return reply.error();
  const auto f = split(reply.value(), ',');
  std::optional<double> v;
  if (f.size() == 3 && f[0] == "rk" && f[1] == std::to_string(axis)) v = parse_number(f[2]);
  if (!v)
    return error(Errc::protocol_error,
                 fmt::format("cannot parse reply '{}' to '{}' (expected 'rk,{},<value>')",
                             printable(reply.value()), cmd, axis));
  return *v;
}

core::Status Nv40SerialStage::handshake() {
  // The amplifier answers ERR? whatever its state, which also clears a stale latched error.
  auto reply = query("ERR?", true);
  if (!reply) return reply.error();
  if (clean_reply(reply.value()).rfind("ERROR,", 0) != 0)
    return error(Errc::protocol_error,
                 fmt::format("cannot parse reply '{}' to 'ERR?' (is this an NV 40/3?)",
                             printable(reply.value())));
  return {};
}

core::Status Nv40SerialStage::arm() {
  for (int axis = 0; axis < config_.axis_count; ++axis) {
    const std::string cmd = fmt::format("setk,{},1", axis);
    if (auto st = send(cmd); st) return st;
    if (auto st = check_device_error(cmd); st) return st;
    auto v = read_channel(axis);
    if (!v) return v.error();
    const auto& lim = config_.limits[static_cast<std::size_t>(axis)];
    if (*v < lim.min_v - 1e-3 || *v > lim.max_v + 1e-3)
      return error(Errc::out_of_range,
                   fmt::format("enable refused: channel {} is at {:.3f} V, outside the configured "
                               "limits [{}, {}] V",
                               axis, *v, lim.min_v, lim.max_v));
    last_milli_[static_cast<std::size_t>(axis)] = std::lround(*v * 1000.0);
    closed_[static_cast<std::size_t>(axis)] = false;
  }
  return {};
}

core::Result<double> Nv40SerialStage::command_milli(int axis, long target, long min_milli,
                                                    long max_milli, long step_milli) {
  const auto a = static_cast<std::size_t>(axis);
  target = std::clamp(target, min_milli, max_milli);
  step_milli = std::max(1L, step_milli);
  while (last_milli_[a] != target) {
    const long delta = std::clamp(target - last_milli_[a], -step_milli, step_milli);
    const long next = std::clamp(last_milli_[a] + delta, min_milli, max_milli);
    const std::string cmd = fmt::format("set,{},{}", axis, format_milli(next));
    if (auto st = send(cmd); st) return st;
    // Sent is as good as applied for the step limit: the next command starts from here.
    last_milli_[a] = next;
    if (config_.check_errors_after_set)
      if (auto st = check_device_error(cmd); st) return st;
  }
  return target / 1000.0;
}

core::Result<double> Nv40SerialStage::set_voltage_v(int axis, double voltage_v) {
  if (auto st = check_axis(axis); st) return st;
  if (auto st = require_enabled("set_voltage_v"); st) return st;
  if (!std::isfinite(voltage_v))
    return error(Errc::invalid_argument,
                 fmt::format("set_voltage_v({}, {}): not a finite voltage", axis, voltage_v));
  if (closed_[static_cast<std::size_t>(axis)])
    return error(
        Errc::failed_precondition,
        fmt::format("axis {} is in closed loop: command micrometres with move_to_um", axis));
  const auto& lim = config_.limits[static_cast<std::size_t>(axis)];
  const long min_milli = static_cast<long>(std::ceil(lim.min_v * 1000.0 - 1e-6));
  const long max_milli = static_cast<long>(std::floor(lim.max_v * 1000.0 + 1e-6));
  const long step_milli = static_cast<long>(std::floor(lim.max_step_v * 1000.0 + 1e-6));
  const double clamped = std::clamp(voltage_v, min_milli / 1000.0, max_milli / 1000.0);
  return command_milli(axis, std::lround(clamped * 1000.0), min_milli, max_milli, step_milli);
}

core::Result<double> Nv40SerialStage::voltage_v(int axis) {
  if (auto st = check_axis(axis); st) return st;
  if (auto st = require_connected("voltage_v"); st) return st;
  return read_channel(axis);
}

core::Result<std::array<double, 3>> Nv40SerialStage::measure_v() {
  if (auto st = require_connected("measure"); st) return st;
  auto reply = query("measure", true);
  if (!reply) return reply.error();
  const auto f = split(reply.value(), ',');
  std::array<double, 3> out{};
  bool ok = f.size() == 4 && f[0] == "aw";
  for (std::size_t i = 0; ok && i < 3; ++i) {
    auto v = parse_number(f[i + 1]);
    ok = v.has_value();
    if (ok) out[i] = *v;
  }
  if (!ok)
    return error(Errc::protocol_error,
                 fmt::format("cannot parse reply '{}' to 'measure' (expected 'aw,<x>,<y>,<z>')",
                             printable(reply.value())));
  return out;
}

VoltageLimits Nv40SerialStage::limits_v(int axis) const {
  return config_.limits.at(static_cast<std::size_t>(std::clamp(axis, 0, 2)));
}

RangeUm Nv40SerialStage::limits_um(int axis) const {
  const auto lim = limits_v(axis);
  const double zero_v = config_.hardware.min_v;
  return {(lim.min_v - zero_v) * config_.um_per_v, (lim.max_v - zero_v) * config_.um_per_v};
}

core::Result<double> Nv40SerialStage::move_to_um(int axis, double position_um) {
  if (auto st = check_axis(axis); st) return st;
  if (auto st = require_enabled("move_to_um"); st) return st;
  if (!std::isfinite(position_um))
    return error(Errc::invalid_argument,
                 fmt::format("move_to_um({}, {}): not a finite position", axis, position_um));
  const auto lim = limits_v(axis);
  if (!closed_[static_cast<std::size_t>(axis)]) {
    const double zero_v = config_.hardware.min_v;
    auto v = set_voltage_v(axis, zero_v + position_um / config_.um_per_v);
    if (!v) return v.error();
    return (*v - zero_v) * config_.um_per_v;
  }
  const auto range = limits_um(axis);
  const long step_nm =
      static_cast<long>(std::floor(lim.max_step_v * config_.um_per_v * 1000.0 + 1e-6));
  const long min_nm = static_cast<long>(std::ceil(range.min_um * 1000.0 - 1e-6));
  const long max_nm = static_cast<long>(std::floor(range.max_um * 1000.0 + 1e-6));
  return command_milli(axis,
                       std::lround(std::clamp(position_um, range.min_um, range.max_um) * 1000.0),
                       min_nm, max_nm, step_nm);
}

core::Result<double> Nv40SerialStage::position_um(int axis) {
  if (auto st = check_axis(axis); st) return st;
  if (auto st = require_connected("position_um"); st) return st;
  auto value = read_channel(axis);
  if (!value) return value.error();
  if (closed_[static_cast<std::size_t>(axis)]) return *value;
  return (*value - config_.hardware.min_v) * config_.um_per_v;
}

core::Status Nv40SerialStage::set_closed_loop(int axis, bool on) {
  if (auto st = check_axis(axis); st) return st;
  if (auto st = require_enabled("set_closed_loop"); st) return st;
  const std::string cmd = fmt::format("{},{},{}", config_.closed_loop_command, axis, on ? 1 : 0);
  if (auto st = send(cmd); st) return st;
  if (auto st = check_device_error(cmd); st) return st;
  closed_[static_cast<std::size_t>(axis)] = on;
  // The set point unit changed (V <-> um): restart the step limit from the amplifier's reading.
  auto v = read_channel(axis);
  if (!v) return v.error();
  last_milli_[static_cast<std::size_t>(axis)] = std::lround(*v * 1000.0);
  return {};
}

}  // namespace semservo::hw
