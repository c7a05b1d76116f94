#include "semservo/hw/mm3a_serial_manipulator.hpp"

#include "semservo/hw/serial_exchange.hpp"

#include <algorithm>
#include <charconv>
#include <optional>

#include <fmt/format.h>
#include <sstream>
#include <vector>

namespace semservo::hw {
namespace {

using core::Errc;
using core::Error;

constexpr char kAxisNames[3] = {'A', 'B', 'C'};

std::string trim(std::string s) {
  auto sp = [](char c) { return c == '\r' || c == '\n' || c == ' ' || c == '\t'; };
  while (!s.empty() && sp(s.front())) s.erase(s.begin());
  while (!s.empty() && sp(s.back())) s.pop_back();
  return s;
}

/// Largest step counter accepted from the controller (2^31 - 1: far beyond any travel).
constexpr long kMaxCounter = 2147483647L;

std::optional<std::array<long, 3>> parse_counters(const std::string& s) {
  std::istringstream in(s);
  std::array<long, 3> out{};
  for (int i = 0; i < 3; ++i) {
    std::string name, value;
    if (!(in >> name >> value) || name.size() != 1 || name[0] != kAxisNames[i]) return std::nullopt;
    auto [p, ec] = std::from_chars(value.data(), value.data() + value.size(), out[i]);
    if (ec != std::errc() || p != value.data() + value.size()) return std::nullopt;
    // A counter this far out is a garbled reply, and the move arithmetic on it would overflow.
    if (out[i] > kMaxCounter || out[i] < -kMaxCounter) return std::nullopt;
  }
  std::string extra;
  if (in >> extra) return std::nullopt;
  return out;
}

}  // namespace

SerialConfig mm3a_serial_config() {
  SerialConfig c;
  c.baud = 19200;
  c.flow = FlowControl::none;
  return c;
}

Mm3aSerialManipulator::Mm3aSerialManipulator(std::unique_ptr<SerialLine> line, Mm3aConfig config)
    : SerialDeviceDriver(std::move(line)), config_(config) {}

Mm3aSerialManipulator::~Mm3aSerialManipulator() { disconnect(); }

std::string Mm3aSerialManipulator::name() const { return "MM3A on " + line_->path(); }

core::Status Mm3aSerialManipulator::send(const std::string& command) {
  if (on_command) on_command(command);
  if (auto st = line_->write(command, config_.reply_timeout); st)
    return error(st.code == make_error_code(Errc::timeout) ? Errc::timeout : Errc::unavailable,
                 fmt::format("sending '{}' failed: {}", command, st.message()));
  return {};
}

core::Result<std::string> Mm3aSerialManipulator::query(const std::string& command, bool retry) {
  const SerialExchange ex{name(), '\n', &trim, config_.reply_timeout};
  auto reply = serial_query(
      *line_, ex, command, [&] { return send(command); },
      retry ? 1 + std::max(0, config_.read_retries) : 1);
  if (reply && reply.value().rfind("error:", 0) == 0)
    return error(Errc::failed_precondition,
                 fmt::format("the controller answered \"{}\" to '{}'", reply.value(), command));
  return reply;
}

core::Status Mm3aSerialManipulator::handshake() {
  auto v = query("version;", true);
  if (!v) return v.error();
  if (v.value().find("MM3A") == std::string::npos)
    return error(Errc::protocol_error, fmt::format("cannot parse reply '{}' to 'version;' (is "
                                                   "this an MM3A controller?)",
                                                   printable(v.value())));
  return {};
}

core::Status Mm3aSerialManipulator::arm() {
  auto c = counters();
  if (!c) return c.error();
  return {};
}

core::Result<std::array<long, 3>> Mm3aSerialManipulator::counters() {
  if (auto st = require_connected("counterread"); st) return st;
  auto r = query("counterread;", true);
  if (!r) return r.error();
  auto c = parse_counters(r.value());
  if (!c)
    return error(
        Errc::protocol_error,
        fmt::format("cannot parse reply '{}' to 'counterread;' (expected 'A <n> B <n> C <n>')",
                    printable(r.value())));
  counters_ = *c;
  return *c;
}

core::Status Mm3aSerialManipulator::reset_counters() {
  if (auto st = require_connected("counterreset"); st) return st;
  if (auto st = send("counterreset;"); st) return st;
  auto c = counters();
  if (!c) return c.error();
  if (*c != std::array<long, 3>{0, 0, 0})
    return error(Errc::internal, "counters did not reset to zero");
  return {};
}

core::Result<long> Mm3aSerialManipulator::move_steps(int axis, long steps) {
  if (axis < 0 || axis > 2)
    return error(Errc::invalid_argument,
                 fmt::format("axis {} does not exist (axes 0..2 = A..C)", axis));
  if (auto st = require_enabled("move"); st) return st;
  const long n = std::clamp(steps, -config_.max_steps_per_command, config_.max_steps_per_command);
  if (n == 0) return 0L;
  const auto before = counters_[static_cast<std::size_t>(axis)];
  const std::string cmd = fmt::format("coarse {} {:+d};", kAxisNames[axis], n);
  if (auto st = send(cmd); st) return st;
  if (config_.verify_moves) {
    auto c = counters();
    if (!c) return c.error();
    const long moved = (*c)[static_cast<std::size_t>(axis)] - before;
    if (moved != n)
      return error(Errc::internal, fmt::format("counter {} moved by {:+d} steps after '{}' "
                                               "(axis stalled?)",
                                               kAxisNames[axis], moved, cmd));
  } else {
    counters_[static_cast<std::size_t>(axis)] += n;
  }
  return n;
}

core::Status Mm3aSerialManipulator::set_amplitude(int axis, int amplitude) {
  if (axis < 0 || axis > 2)
    return error(Errc::invalid_argument, fmt::format("axis {} does not exist", axis));
  if (auto st = require_connected("set_amplitude"); st) return st;
  if (amplitude < 1 || amplitude > 80)
    return error(Errc::out_of_range, fmt::format("amplitude {} outside 1..80", amplitude));
  for (const char* which : {"amplitudepos", "amplitudeneg"})
    if (auto st = send(fmt::format("{} {} {};", which, kAxisNames[axis], amplitude)); st) return st;
  return {};
}

}  // namespace semservo::hw
