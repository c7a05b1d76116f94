#include "semservo/hw/fake_remcon32.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <sstream>
#include <thread>

#include "semservo/hw/remcon_column.hpp"
#include "semservo/hw/remcon_protocol.hpp"
#include "semservo/hw/scan_controller.hpp"

namespace semservo::hw {

using core::Errc;
using core::Error;

InMemoryColumnPlant::InMemoryColumnPlant()
    : values_{{"magnification", 1000},
              {"wd_mm", 10},
              {"beam_kv", 10},
              {"probe_current_pa", 100},
              {"stigmator_x", 0},
              {"stigmator_y", 0},
              {"brightness", 50},
              {"contrast", 50},
              {"scan_rotation_deg", 0},
              {"aperture_um", 30},
              {std::string(kBlankedParam), 0},
              {std::string(kExternalScanParam), 0}} {}

core::Result<double> InMemoryColumnPlant::get(std::string_view name) const {
  std::lock_guard lock(mu_);
  auto it = values_.find(name);
  if (it == values_.end())
    return Error(Errc::not_found, fmt::format("unknown column parameter '{}'", name));
  return it->second;
}

core::Status InMemoryColumnPlant::set(std::string_view name, double value) {
  std::lock_guard lock(mu_);
  auto it = values_.find(name);
  if (it == values_.end())
    return {Errc::not_found, fmt::format("unknown column parameter '{}'", name)};
  if (const ParamSpec* spec = find_param_spec(name)) {
    if (auto st = validate_param(*spec, value); st) return st;
  } else if (value != 0 && value != 1) {
    return {Errc::out_of_range, fmt::format("{}: value {} must be 0 or 1", name, value)};
  }
  it->second = value;
  history_.emplace_back(std::string(name), value);
  return {};
}

std::vector<std::pair<std::string, double>> InMemoryColumnPlant::history() const {
  std::lock_guard lock(mu_);
  return history_;
}

namespace {

std::vector<std::string> split_words(const std::string& s) {
  std::vector<std::string> out;
  std::istringstream in(s);
  for (std::string w; in >> w;) out.push_back(w);
  return out;
}

std::optional<double> number(const std::string& s) {
  auto v = remcon::parse_numbers(s);
  if (!v || v->size() != 1) return std::nullopt;
  return (*v)[0];
}

constexpr std::size_t kMaxCommandLength = 64;

}  // namespace

FakeRemcon32::FakeRemcon32(std::shared_ptr<ColumnPlant> plant)
    : FakeRemcon32(std::move(plant), Options{}) {}

FakeRemcon32::FakeRemcon32(std::shared_ptr<ColumnPlant> plant, Options options)
    : PtyFakeDevice('\r', options.point_electronic ? "\r" : "\r\n"),
      plant_(std::move(plant)),
      options_(std::move(options)) {
  const double deg = plant_->get("scan_rotation_deg").value_or(0.0);
  scan_rotation_on_ = deg != 0;
  sro_wire_deg_ = std::fmod(deg + 360.0, 360.0);
}

FakeRemcon32::~FakeRemcon32() { stop(); }

void FakeRemcon32::set_error(const std::string& cmd, int code) {
  std::lock_guard lock(device_mu_);
  if (code < 0)
    errors_.erase(cmd);
  else
    errors_[cmd] = code;
}

void FakeRemcon32::clear_errors() {
  std::lock_guard lock(device_mu_);
  errors_.clear();
}

void FakeRemcon32::stall_next(std::chrono::milliseconds stall, int count) {
  std::lock_guard lock(device_mu_);
  stall_ = stall;
  stall_count_ = count;
}

void FakeRemcon32::fault_next(LineFault fault, int count) {
  std::lock_guard lock(device_mu_);
  fault_ = fault;
  fault_count_ = count;
}

bool FakeRemcon32::external_scan() const {
  std::lock_guard lock(device_mu_);
  return external_scan_;
}

core::Status FakeRemcon32::link_at(const std::string& link) {
  std::error_code ec;
  std::filesystem::remove(link, ec);
  std::filesystem::create_symlink(device_path(), link, ec);
  if (ec)
    return {Errc::unavailable,
            fmt::format("cannot link {} to {}: {}", link, device_path(), ec.message())};
  link_ = link;
  return {};
}

core::Status FakeRemcon32::restart() {
  stop();
  if (auto st = start(); st) return st;
  return link_.empty() ? core::Status{} : link_at(link_);
}

double FakeRemcon32::eht_actual_kv() const {
  const double target = plant_->get("beam_kv").value_or(0.0);
  if (!eht_ramping_ || options_.eht_ramp_kv_per_s <= 0) return target;
  const double t =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - eht_t0_).count();
  const double step = options_.eht_ramp_kv_per_s * t;
  if (std::abs(target - eht_from_kv_) <= step) return target;
  return eht_from_kv_ + std::copysign(step, target - eht_from_kv_);
}

FakeRemcon32::Reply FakeRemcon32::set_plant(std::string_view name, double value) {
  if (auto st = plant_->set(name, value); st)
    return {false, st.code == make_error_code(Errc::out_of_range) ? "*603" : "*616", {}};
  return {false, ">", {}};
}

FakeRemcon32::Reply FakeRemcon32::read_plant(std::string_view name, double scale) {
  auto v = plant_->get(name);
  if (!v) return {false, "*614", {}};  // the plant lacks it: as an option not fitted
  return {false, fmt::format(">{}", remcon::format_number(*v * scale)), {}};
}

std::optional<std::string> FakeRemcon32::handle_request(const std::string& request) {
  const auto words = split_words(request);
  if (words.empty()) return std::nullopt;  // the null command
  std::string word = words[0];
  std::transform(word.begin(), word.end(), word.begin(),
                 [](unsigned char c) { return static_cast<char>(std::toupper(c)); });
  Reply r;
  if (auto it = errors_.find(word); it != errors_.end()) {
    r = it->second == 0 ? Reply{true, {}, {}} : Reply{false, fmt::format("*{}", it->second), {}};
  } else if (request.size() > kMaxCommandLength) {
    r = {false, "*617", {}};
  } else {
    r = execute(word, std::vector<std::string>(words.begin() + 1, words.end()));
  }
  if (r.invalid) {
    send_now("#");
    return std::nullopt;
  }
  LineFault fault = LineFault::none;
  if (fault_count_ > 0 && --fault_count_ >= 0) fault = fault_;
  auto delay = options_.reply_delay + r.delay;
  if (stall_count_ > 0) {
    --stall_count_;
    delay += stall_;
  }
  if (fault != LineFault::drop_ack) send_now("@");
  std::this_thread::sleep_for(delay);
  if (fault == LineFault::garble_result) {
    send_now("\x01>?%\xfe garbled");
  } else if (fault != LineFault::drop_result) {
    send_now(r.result);
    if (fault == LineFault::duplicate_result) send_now(r.result);
  }
  return std::nullopt;
}

FakeRemcon32::Reply FakeRemcon32::execute(const std::string& word,
                                          const std::vector<std::string>& args) {
  const bool query = !word.empty() && word.back() == '?';
  const std::size_t want = query ? 0 : (word == "STIM" ? 2 : 1);
  if (args.size() != want) return {true, {}, {}};  // wrong argument count: `#`
  std::vector<double> v;
  for (const auto& a : args) {
    auto x = number(a);
    if (!x) return {false, "*602", {}};
    v.push_back(*x);
  }
  auto flag = [&](double x) { return x == 0 || x == 1; };
  if (word == "VER?") return {false, fmt::format(">{}", options_.version), {}};
  if (word == "MAG") return set_plant("magnification", v[0]);
  if (word == "MAG?") return read_plant("magnification");
  if (word == "FOCS") return set_plant("wd_mm", v[0]);
  if (word == "FOC?") return read_plant("wd_mm");
  if (word == "EHT") {
    const double from = eht_actual_kv();
    Reply r = set_plant("beam_kv", v[0]);
    if (r.result == ">") {
      eht_from_kv_ = from;
      eht_t0_ = std::chrono::steady_clock::now();
      eht_ramping_ = true;
    }
    return r;
  }
  if (word == "EHT?")
    return {false, fmt::format(">{}", remcon::format_number(eht_actual_kv())), {}};
  if (word == "PROB") return set_plant("probe_current_pa", v[0] * 1e12);
  if (word == "PRB?") return read_plant("probe_current_pa", 1e-12);
  if (word == "STIM") {
    const auto old_x = plant_->get("stigmator_x").value_or(0.0);
    Reply r = set_plant("stigmator_x", v[0]);
    if (r.result == ">") r = set_plant("stigmator_y", v[1]);
    if (r.result != ">") plant_->set("stigmator_x", old_x);  // both or neither
    return r;
  }
  if (word == "STI?") {
    auto x = plant_->get("stigmator_x");
    auto y = plant_->get("stigmator_y");
    if (!x || !y) return {false, "*614", {}};
    return {false, fmt::format(">{} {}", remcon::format_number(*x), remcon::format_number(*y)), {}};
  }
  if (word == "BGTT") return set_plant("brightness", v[0]);
  if (word == "BGT?") return read_plant("brightness");
  if (word == "CRST") return set_plant("contrast", v[0]);
  if (word == "CST?") return read_plant("contrast");
  if (word == "SRO" || word == "SRON") {
    if (word == "SRO" && (v[0] < 0 || v[0] >= 360)) return {false, "*603", {}};
    if (word == "SRON" && !flag(v[0])) return {false, "*603", {}};
    const double wire = word == "SRO" ? v[0] : sro_wire_deg_;
    const bool on = word == "SRON" ? v[0] == 1 : scan_rotation_on_;
    const double signed_deg = wire > 180 ? wire - 360 : wire;
    Reply r = set_plant("scan_rotation_deg", on ? signed_deg : 0.0);
    if (r.result == ">") {
      sro_wire_deg_ = wire;
      scan_rotation_on_ = on;
    }
    return r;
  }
  if (word == "SRO?") return {false, fmt::format(">{}", remcon::format_number(sro_wire_deg_)), {}};
  if (word == "BBLK") return flag(v[0]) ? set_plant(kBlankedParam, v[0]) : Reply{false, "*603", {}};
  if (word == "BBL?" && !options_.point_electronic) return read_plant(kBlankedParam);
  if (word == "EDX") {
    if (!flag(v[0])) return {false, "*603", {}};
    Reply r = set_plant(kExternalScanParam, v[0]);
    if (r.result == ">") {
      const bool changed = external_scan_ != (v[0] == 1);
      external_scan_ = v[0] == 1;
      if (changed) r.delay = options_.edx_delay;  // switching the scan source is slow
    }
    return r;
  }
  if (word == "EXS?") return {false, fmt::format(">{}", external_scan_ ? 1 : 0), {}};
  if (word == "APER") {
    const auto& t = options_.aperture_um;
    if (v[0] != std::floor(v[0]) || v[0] < 1 || v[0] > static_cast<double>(t.size()))
      return {false, "*603", {}};
    return set_plant("aperture_um", t[static_cast<std::size_t>(v[0]) - 1]);
  }
  if (word == "APR?") {
    auto um = plant_->get("aperture_um");
    if (!um) return {false, "*614", {}};
    const auto& t = options_.aperture_um;
    const auto it = std::find(t.begin(), t.end(), *um);
    if (it == t.end()) return {false, "*613", {}};
    return {false, fmt::format(">{}", it - t.begin() + 1), {}};
  }
  return {false, "*600", {}};
}

}  // namespace semservo::hw
