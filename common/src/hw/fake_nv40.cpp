#include "semservo/hw/fake_nv40.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <charconv>
#include <cmath>
#include <sstream>
#include <vector>

namespace semservo::hw {
namespace {

std::vector<std::string> split_commas(const std::string& s) {
  std::vector<std::string> out;
  std::string item;
  std::istringstream in(s);
  while (std::getline(in, item, ',')) out.push_back(item);
  if (!s.empty() && s.back() == ',') out.emplace_back();
  return out;
}

std::optional<double> parse_number(const std::string& s) {
  if (s.empty()) return std::nullopt;
  double v = 0;
  auto [p, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (ec != std::errc() || p != s.data() + s.size() || !std::isfinite(v)) return std::nullopt;
  return v;
}

std::optional<int> parse_channel(const std::string& s) {
  if (s.size() != 1 || s[0] < '0' || s[0] > '2') return std::nullopt;
  return s[0] - '0';
}

constexpr double kNominalUmPerV = 100.0 / 150.0;

}  // namespace

FakeNv40::FakeNv40(std::shared_ptr<PiezoPlant> plant) : FakeNv40(std::move(plant), Options{}) {}
FakeNv40::FakeNv40(std::shared_ptr<PiezoPlant> plant, Options options)
    : PtyFakeDevice('\r', "\r"), plant_(std::move(plant)), options_(options) {}
FakeNv40::~FakeNv40() { stop(); }

bool FakeNv40::remote(int channel) const {
  std::lock_guard lock(device_mu_);
  return remote_.at(static_cast<std::size_t>(channel));
}

bool FakeNv40::closed_loop(int channel) const {
  std::lock_guard lock(device_mu_);
  return closed_.at(static_cast<std::size_t>(channel));
}

std::optional<std::string> FakeNv40::reply(std::string r) const {
  if (options_.prompt) return "NV403CL>" + r;
  return r;
}

std::optional<std::string> FakeNv40::handle_request(const std::string& request) {
  if (request.empty()) return std::nullopt;
  const auto f = split_commas(request);
  const std::string& cmd = f[0];
  auto param_error = [&] {
    latch(fmt::format("Parameter error in command: {}", request));
    return std::nullopt;
  };
  if (cmd == "ERR?") {
    std::string text = error_.empty() ? "OK. No error." : error_;
    error_.clear();
    return reply(fmt::format("ERROR,\"{}\"", text));
  }
  if (cmd == "ver") return reply("NV40/3 fake, semservo");
  if (cmd == "setk") {
    if (f.size() != 3) return param_error();
    auto ch = parse_channel(f[1]);
    if (!ch || (f[2] != "0" && f[2] != "1")) return param_error();
    remote_[*ch] = f[2] == "1";
    return std::nullopt;
  }
  if (cmd == "chloop" || cmd == "cloop") {
    if (f.size() != 3) return param_error();
    auto ch = parse_channel(f[1]);
    if (!ch || (f[2] != "0" && f[2] != "1")) return param_error();
    if (f[2] == "1" && !options_.closed_loop_capable) {
      latch("Closed loop not available: no position sensor");
      return std::nullopt;
    }
    closed_[*ch] = f[2] == "1";
    return std::nullopt;
  }
  if (cmd == "set") {
    if (f.size() != 3) return param_error();
    auto ch = parse_channel(f[1]);
    auto value = parse_number(f[2]);
    if (!ch || !value) return param_error();
    if (!remote_[*ch]) {
      latch(fmt::format("Remote control is off for channel {}: send setk,{},1", *ch, *ch));
      return std::nullopt;
    }
    if (!closed_[*ch]) {
      if (*value < options_.min_v || *value > options_.max_v) return param_error();
      plant_->set_voltage_v(*ch, *value);
      return std::nullopt;
    }
    // Closed loop: the amplifier regulates the voltage until the sensor reads the set point.
    const double max_um = (options_.max_v - options_.min_v) * kNominalUmPerV;
    if (*value < 0 || *value > max_um) return param_error();
    double v = plant_->voltage_v(*ch);
    for (int i = 0; i < 50; ++i) {
      auto pos = plant_->position_um(*ch);
      if (!pos) break;
      const double err_um = *value - *pos;
      if (std::abs(err_um) < 1e-4) break;
      v = std::clamp(v + err_um / kNominalUmPerV, options_.min_v, options_.max_v);
      plant_->set_voltage_v(*ch, v);
    }
    return std::nullopt;
  }
  if (cmd == "rk") {
    if (f.size() != 2) return param_error();
    auto ch = parse_channel(f[1]);
    if (!ch) return param_error();
    double value = plant_->voltage_v(*ch);
    if (closed_[*ch]) value = plant_->position_um(*ch).value_or(0.0);
    return reply(fmt::format("rk,{},{:.3f}", *ch, value));
  }
  if (cmd == "measure") {
    if (f.size() != 1) return param_error();
    double v[3];
    for (int ch = 0; ch < 3; ++ch)
      v[ch] = closed_[ch] ? plant_->position_um(ch).value_or(0.0) : plant_->voltage_v(ch);
    return reply(fmt::format("aw,{:.3f},{:.3f},{:.3f}", v[0], v[1], v[2]));
  }
  latch(fmt::format("Unknown command: {}", cmd));
  return std::nullopt;
}

}  // namespace semservo::hw
