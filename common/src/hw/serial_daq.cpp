#include "semservo/hw/serial_daq.hpp"

#include <charconv>
#include <cmath>
#include <sstream>
#include <vector>

#include <fmt/format.h>

#include "semservo/hw/serial_exchange.hpp"

namespace semservo::hw {
namespace {

using core::Errc;
using core::Error;

std::string trim(std::string s) {
  auto sp = [](char c) { return c == '\r' || c == '\n' || c == ' ' || c == '\t'; };
  while (!s.empty() && sp(s.front())) s.erase(s.begin());
  while (!s.empty() && sp(s.back())) s.pop_back();
  return s;
}

std::vector<std::string> words(const std::string& s) {
  std::istringstream in(s);
  std::vector<std::string> out;
  for (std::string w; in >> w;) out.push_back(w);
  return out;
}

std::optional<double> parse_number(const std::string& s) {
  double v = 0;
  auto [p, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (s.empty() || ec != std::errc() || p != s.data() + s.size() || !std::isfinite(v))
    return std::nullopt;
  return v;
}

std::optional<int> parse_channel(const std::string& s) {
  int v = 0;
  auto [p, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (s.empty() || ec != std::errc() || p != s.data() + s.size() || v < 0) return std::nullopt;
  return v;
}

}  // namespace

SerialDaq::SerialDaq(std::unique_ptr<SerialLine> line, std::chrono::milliseconds reply_timeout)
    : line_(std::move(line)), timeout_(reply_timeout) {}

std::string SerialDaq::name() const {
  return fmt::format("DAQ bridge on {}{}", line_->path(), id_.empty() ? "" : " (" + id_ + ")");
}

core::Result<std::string> SerialDaq::query(const std::string& request) {
  const SerialExchange ex{name(), '\n', &trim, timeout_};
  auto send = [&]() -> core::Status {
    if (auto st = line_->write(request + "\n", timeout_))
      return {st.code, fmt::format("{}: sending '{}' failed: {}", name(), request, st.message())};
    return {};
  };
  auto r = serial_query(*line_, ex, request, send, 1);
  if (!r) return r.error();
  if (r->rfind("ERR", 0) == 0) {
    return Error(Errc::failed_precondition,
                 fmt::format("{}: '{}' refused: {}", name(), request, trim(r->substr(3))));
  }
  return r;
}

core::Status SerialDaq::open() {
  if (open_) return {};
  if (auto st = line_->open()) return {st.code, fmt::format("{}: {}", name(), st.message())};
  auto id = query("ID?");
  if (!id) {
    line_->close();
    return id.error();
  }
  id_ = *id;
  auto range = query("RANGE?");
  if (!range) {
    line_->close();
    return range.error();
  }
  const auto w = words(*range);
  std::optional<double> v[4];
  for (std::size_t i = 0; i < 4 && i < w.size(); ++i) v[i] = parse_number(w[i]);
  if (w.size() != 4 || !v[0] || !v[1] || !v[2] || !v[3] || *v[0] >= *v[1] || *v[2] >= *v[3]) {
    line_->close();
    return {Errc::protocol_error,
            fmt::format("{}: cannot parse '{}' as the ranges 'ao_min ao_max ai_min ai_max'", name(),
                        printable(*range))};
  }
  ao_ = {*v[0], *v[1]};
  ai_ = {*v[2], *v[3]};
  open_ = true;
  return {};
}

void SerialDaq::close() {
  open_ = false;
  line_->close();
}

core::Status SerialDaq::write_analog_v(int ao_channel, double voltage_v) {
  if (!open_) return {Errc::failed_precondition, name() + ": not open"};
  auto r = query(fmt::format("AO {} {:.6f}", ao_channel, voltage_v));
  if (!r) return r.error();
  if (*r != "OK") {
    return {Errc::protocol_error,
            fmt::format("{}: expected OK to AO {}, got '{}'", name(), ao_channel, printable(*r))};
  }
  return {};
}

core::Result<double> SerialDaq::read_analog_v(int ai_channel) {
  if (!open_) return Error(Errc::failed_precondition, name() + ": not open");
  auto r = query(fmt::format("AI {}", ai_channel));
  if (!r) return r.error();
  auto v = parse_number(*r);
  if (!v) {
    return Error(Errc::protocol_error, fmt::format("{}: cannot parse '{}' as AI {} volts", name(),
                                                   printable(*r), ai_channel));
  }
  return *v;
}

FakeSerialDaq::FakeSerialDaq(std::shared_ptr<Daq> daq)
    : PtyFakeDevice('\n', "\n"), daq_(std::move(daq)) {}
FakeSerialDaq::~FakeSerialDaq() { stop(); }

std::optional<std::string> FakeSerialDaq::handle_request(const std::string& request) {
  const auto w = words(request);
  if (w.empty()) return std::nullopt;
  if (!daq_->is_open()) {
    if (auto st = daq_->open()) return "ERR " + st.message();
  }
  if (w[0] == "ID?" && w.size() == 1) return daq_->name();
  if (w[0] == "RANGE?" && w.size() == 1) {
    const auto ao = daq_->ao_range_v(), ai = daq_->ai_range_v();
    return fmt::format("{} {} {} {}", ao.min_v, ao.max_v, ai.min_v, ai.max_v);
  }
  if (w[0] == "AO" && w.size() == 3) {
    auto ch = parse_channel(w[1]);
    auto v = parse_number(w[2]);
    if (!ch || !v) return fmt::format("ERR cannot parse '{}'", request);
    if (auto st = daq_->write_analog_v(*ch, *v)) return "ERR " + st.message();
    return std::string("OK");
  }
  if (w[0] == "AI" && w.size() == 2) {
    auto ch = parse_channel(w[1]);
    if (!ch) return fmt::format("ERR cannot parse '{}'", request);
    auto v = daq_->read_analog_v(*ch);
    if (!v) return "ERR " + v.error().message();
    return fmt::format("{:.6f}", *v);
  }
  return fmt::format("ERR unknown request '{}'", request);
}

}  // namespace semservo::hw
