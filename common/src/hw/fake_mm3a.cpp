#include "semservo/hw/fake_mm3a.hpp"

#include <fmt/format.h>
#include <charconv>
#include <sstream>
#include <vector>

namespace semservo::hw {
namespace {

std::vector<std::string> words(const std::string& s) {
  std::istringstream in(s);
  std::vector<std::string> out;
  for (std::string w; in >> w;) out.push_back(w);
  return out;
}

int axis_index(const std::string& w) {
  if (w == "A") return 0;
  if (w == "B") return 1;
  if (w == "C") return 2;
  return -1;
}

std::optional<long> parse_long(std::string s) {
  if (!s.empty() && s[0] == '+') s.erase(0, 1);
  long v = 0;
  auto [p, ec] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (s.empty() || ec != std::errc() || p != s.data() + s.size()) return std::nullopt;
  return v;
}

}  // namespace

FakeMm3a::FakeMm3a(std::shared_ptr<ManipulatorPlant> plant)
    : PtyFakeDevice(';', "\r\n"), plant_(std::move(plant)) {}
FakeMm3a::~FakeMm3a() { stop(); }

void FakeMm3a::set_stalled(bool on) {
  std::lock_guard lock(device_mu_);
  stalled_ = on;
}

std::optional<std::string> FakeMm3a::handle_request(const std::string& request) {
  const auto w = words(request);
  if (w.empty()) return std::nullopt;
  const std::string& cmd = w[0];
  auto bad = [&] { return fmt::format("error: cannot parse '{};'", request); };
  if (cmd == "version" && w.size() == 1) return std::string("MM3A-EM fake 1.0 (semservo)");
  if (cmd == "counterread" && w.size() == 1)
    return fmt::format("A {} B {} C {}", counters_[0], counters_[1], counters_[2]);
  if (cmd == "counterreset" && w.size() == 1) {
    counters_.fill(0);
    return std::nullopt;
  }
  if (cmd == "coarse" && w.size() == 3) {
    const int a = axis_index(w[1]);
    auto n = parse_long(w[2]);
    if (a < 0 || !n) return bad();
    if (!stalled_) {
      plant_->move_steps(a, *n);
      counters_[static_cast<std::size_t>(a)] += *n;
    }
    return std::nullopt;
  }
  if ((cmd == "amplitudepos" || cmd == "amplitudeneg" || cmd == "speed") && w.size() == 3) {
    const int a = axis_index(w[1]);
    auto n = parse_long(w[2]);
    if (a < 0 || !n || *n < 1 || *n > 80) return bad();
    if (cmd != "speed") amplitude_[static_cast<std::size_t>(a)] = static_cast<int>(*n);
    return std::nullopt;
  }
  if (cmd == "pause" && w.size() == 2 && parse_long(w[1])) return std::nullopt;
  return fmt::format("error: unknown command '{};'", request);
}

}  // namespace semservo::hw
