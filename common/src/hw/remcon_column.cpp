// hw::Column over Zeiss RemCon32: the exchange (ack, result, resynchronisation, reconnection)
// and the mapping of semservo parameters onto RemCon32 commands and units.
#include "semservo/hw/remcon_column.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cctype>
#include <charconv>
#include <cmath>
#include <thread>

#include "semservo/hw/remcon_protocol.hpp"
#include "semservo/hw/scan_controller.hpp"
#include "semservo/hw/serial_exchange.hpp"
#include "semservo/hw/tcp_serial_line.hpp"

namespace semservo::hw {
namespace {

using core::Errc;
using core::Error;
using Clock = std::chrono::steady_clock;

enum class Kind { plain, eht, stigmator, rotation, blank, aperture };

/// One semservo parameter on the wire: `set_cmd value*scale` and `get_cmd` -> value/scale.
struct Mapping {
  std::string_view name;
  std::string_view set_cmd;
  std::string_view get_cmd;
  double scale;  ///< wire value = semservo value * scale
  Kind kind;
};

constexpr Mapping kMappings[] = {
    {"magnification", "MAG", "MAG?", 1.0, Kind::plain},
    {"wd_mm", "FOCS", "FOC?", 1.0, Kind::plain},
    {"beam_kv", "EHT", "EHT?", 1.0, Kind::eht},
    {"probe_current_pa", "PROB", "PRB?", 1e-12, Kind::plain},  // the wire speaks amperes
    {"stigmator_x", "STIM", "STI?", 1.0, Kind::stigmator},
    {"stigmator_y", "STIM", "STI?", 1.0, Kind::stigmator},
    {"brightness", "BGTT", "BGT?", 1.0, Kind::plain},
    {"contrast", "CRST", "CST?", 1.0, Kind::plain},
    {"scan_rotation_deg", "SRO", "SRO?", 1.0, Kind::rotation},
    {kBlankedParam, "BBLK", "BBL?", 1.0, Kind::blank},
    {kExternalScanParam, "EDX", "EXS?", 1.0, Kind::plain},
    {"aperture_um", "APER", "APR?", 1.0, Kind::aperture},
};

const Mapping* find_mapping(std::string_view name) {
  for (const auto& m : kMappings)
    if (m.name == name) return &m;
  return nullptr;
}

bool names_smartsem(std::string_view text) {
  std::string lower(text);
  std::transform(lower.begin(), lower.end(), lower.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return lower.find("smartsem") != std::string::npos;
}

std::chrono::milliseconds left_until(Clock::time_point deadline) {
  return std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
}

bool is(const Error& e, Errc c) { return e.code == make_error_code(c); }

}  // namespace

RemconOptions RemconOptions::point_electronic() {
  RemconOptions o;
  o.eol = "\r";
  o.blank_query = false;
  o.label = "RemCon (Point Electronic)";
  return o;
}

RemconColumn::RemconColumn(std::unique_ptr<SerialLine> line, RemconOptions options)
    : line_(std::move(line)), options_(std::move(options)) {}

RemconColumn::~RemconColumn() { disconnect(); }

std::string RemconColumn::name() const {
  return fmt::format("{} on {}", options_.label, line_->path());
}

Error RemconColumn::error(Errc code, const std::string& what) const {
  return {code, fmt::format("{}: {}", name(), what)};
}

std::string RemconColumn::described(const std::string& cmd, std::string_view what) const {
  return what.empty() ? fmt::format("'{}'", cmd) : fmt::format("'{}' ({})", cmd, what);
}

std::vector<std::string> RemconColumn::params() const {
  std::vector<std::string> out;
  for (const auto& m : kMappings) out.emplace_back(m.name);
  return out;
}

core::Status RemconColumn::connect() {
  wanted_ = true;
  if (connected_) return {};
  if (auto st = line_->open(); st) return error(Errc::unavailable, st.message());
  if (auto st = handshake(); st) {
    line_->close();
    return st;
  }
  connected_ = true;
  return {};
}

void RemconColumn::disconnect() {
  wanted_ = false;
  connected_ = false;
  if (line_) line_->close();
}

core::Result<std::optional<std::string>> RemconColumn::next_line(
    std::chrono::steady_clock::time_point deadline) {
  for (;;) {
    const auto left = left_until(deadline);
    if (left.count() <= 0) return std::optional<std::string>{};
    auto got = line_->read_until('\r', left);  // CR ends every reply; an LF after it is trimmed
    if (!got) {
      if (is(got.error(), Errc::timeout)) continue;
      return got.error();
    }
    if (remcon::parse_line(got.value()).kind != remcon::LineKind::empty)
      return std::optional<std::string>(std::move(got.value()));
  }
}

core::Status RemconColumn::handshake() {
  // The null command clears whatever half-line the SEM holds; then VER? must name SmartSEM.
  line_->discard_input();
  if (auto st = line_->write(options_.eol, options_.write_timeout); st)
    return error(st.code == make_error_code(Errc::timeout) ? Errc::timeout : Errc::unavailable,
                 "handshake: " + st.message());
  auto st = resync(/*strict=*/true);
  if (st && (is(st, Errc::timeout) || is(st, Errc::protocol_error)))
    st = resync(/*strict=*/false);  // one retry, skipping whatever the null command produced
  return st;
}

core::Status RemconColumn::resync(bool strict) {
  line_->discard_input();
  if (auto st = line_->write("VER?" + options_.eol, options_.write_timeout); st)
    return error(is(st, Errc::timeout) ? Errc::timeout : Errc::unavailable, st.message());
  const auto timeout = options_.ack_timeout + options_.result_timeout;
  const auto deadline = Clock::now() + timeout;
  std::string last;
  for (;;) {
    auto got = next_line(deadline);
    if (!got) return error(Errc::unavailable, got.error().message());
    if (!got.value())
      return error(Errc::timeout,
                   last.empty() ? fmt::format("no reply to 'VER?' within {} ms", timeout.count())
                                : fmt::format("no SmartSEM reply to 'VER?' within {} ms (last "
                                              "line '{}')",
                                              timeout.count(), printable(last)));
    const std::string& raw = *got.value();
    const auto l = remcon::parse_line(raw);
    if (l.kind == remcon::LineKind::value && names_smartsem(l.text)) {
      version_ = l.text;
      need_resync_ = false;
      return {};
    }
    // An empty `>` is a setter's result (the null command's, perhaps), never VER?'s answer.
    if (strict && l.kind == remcon::LineKind::value && !l.text.empty())
      return error(Errc::failed_precondition,
                   fmt::format("'VER?' answered '{}', which does not name SmartSEM: not a "
                               "RemCon32 SEM",
                               printable(l.text)));
    if (strict && l.kind == remcon::LineKind::garbled)
      return error(Errc::protocol_error,
                   fmt::format("garbled reply '{}' to 'VER?'", printable(raw)));
    if (l.kind != remcon::LineKind::accepted) last = raw;  // a late reply, or noise: skip it
  }
}

core::Status RemconColumn::reconnect(const Error& why) {
  connected_ = false;
  line_->close();
  if (auto st = line_->open(); st)
    return error(Errc::unavailable, fmt::format("the line dropped ({}) and reopening it failed: {}",
                                                why.message(), st.message()));
  if (auto st = handshake(); st) {
    line_->close();
    return Error(st.code, fmt::format("{} (reconnecting after: {})", st.message(), why.message()));
  }
  connected_ = true;
  return {};
}

core::Result<std::string> RemconColumn::command(const std::string& cmd, std::string_view what) {
  bool reconnected = false;
  if (!connected_) {
    if (!wanted_) return error(Errc::failed_precondition, "not connected (call connect() first)");
    if (auto st = reconnect(Error(Errc::unavailable, "it was down after an earlier call")); st)
      return st;
    reconnected = true;
  }
  if (need_resync_) {
    auto st = resync(/*strict=*/false);
    if (st && is(st, Errc::unavailable) && !reconnected) {
      reconnected = true;
      st = reconnect(st);
    }
    if (st)
      return Error(st.code, fmt::format("{} (resynchronising before {})", st.message(),
                                        described(cmd, what)));
  }
  auto r = exchange_once(cmd, what);
  if (!r && is(r.error(), Errc::unavailable) && !reconnected) {
    if (auto st = reconnect(r.error()); st) return st;
    r = exchange_once(cmd, what);
  }
  if (!r && is(r.error(), Errc::unavailable)) connected_ = false;
  return r;
}

core::Result<std::string> RemconColumn::exchange_once(const std::string& cmd,
                                                      std::string_view what) {
  line_->discard_input();  // a reply that came after an earlier exchange ended is stale
  if (auto st = line_->write(cmd + options_.eol, options_.write_timeout); st)
    return error(is(st, Errc::timeout) ? Errc::timeout : Errc::unavailable,
                 fmt::format("sending {}: {}", described(cmd, what), st.message()));
  const auto deadline = Clock::now() + options_.ack_timeout;
  std::string skipped;
  for (;;) {
    auto got = next_line(deadline);
    if (!got)
      return error(Errc::unavailable,
                   fmt::format("no reply to {}: {}", described(cmd, what), got.error().message()));
    if (!got.value()) {
      need_resync_ = true;
      return error(Errc::timeout,
                   fmt::format("no acknowledge ('@' or '#') to {} within {} ms{}",
                               described(cmd, what), options_.ack_timeout.count(),
                               skipped.empty() ? "" : " (skipped '" + printable(skipped) + "')"));
    }
    const std::string& raw = *got.value();
    const auto l = remcon::parse_line(raw);
    if (l.kind == remcon::LineKind::accepted) return read_result(cmd, what);
    if (l.kind == remcon::LineKind::invalid)
      return error(Errc::invalid_argument,
                   fmt::format("{} refused as invalid ('#': unknown command or wrong arguments)",
                               described(cmd, what)));
    if (l.kind == remcon::LineKind::garbled) {
      need_resync_ = true;
      return error(Errc::protocol_error,
                   fmt::format("garbled reply '{}' to {}", printable(raw), described(cmd, what)));
    }
    skipped = raw;  // a result before the acknowledge: duplicated or late, not ours
  }
}

core::Result<std::string> RemconColumn::read_result(const std::string& cmd, std::string_view what) {
  const auto deadline = Clock::now() + options_.result_timeout;
  for (;;) {
    auto got = next_line(deadline);
    if (!got)
      return error(Errc::unavailable,
                   fmt::format("no result to {}: {}", described(cmd, what), got.error().message()));
    if (!got.value()) {
      need_resync_ = true;
      return error(Errc::timeout,
                   fmt::format("{} acknowledged but no result within {} ms", described(cmd, what),
                               options_.result_timeout.count()));
    }
    const std::string& raw = *got.value();
    const auto l = remcon::parse_line(raw);
    if (l.kind == remcon::LineKind::value) return l.text;
    if (l.kind == remcon::LineKind::error) {
      const auto meaning = remcon::error_meaning(l.code);
      return error(remcon::error_errc(l.code),
                   fmt::format("{} refused with error {} ({})", described(cmd, what), l.code,
                               meaning.empty() ? "not in the RemCon32 error table" : meaning));
    }
    if (l.kind == remcon::LineKind::garbled) {
      need_resync_ = true;
      return error(Errc::protocol_error,
                   fmt::format("garbled result '{}' to {}", printable(raw), described(cmd, what)));
    }
    // `@` or `#` again: a duplicated acknowledge
  }
}

core::Result<std::vector<double>> RemconColumn::query(const std::string& cmd, std::string_view what,
                                                      std::size_t count) {
  auto r = command(cmd, what);
  if (!r) return r.error();
  auto v = remcon::parse_numbers(r.value());
  if (!v || v->size() < count)
    return error(Errc::protocol_error,
                 fmt::format("'{}' ({}) answered '{}', expected {} number{}", cmd, what,
                             printable(r.value()), count, count == 1 ? "" : "s"));
  return *v;
}

core::Status RemconColumn::check_value(std::string_view name, double value) const {
  if (name == kBlankedParam || name == kExternalScanParam) {
    if (value != 0 && value != 1)
      return error(Errc::out_of_range, fmt::format("{}: value {} must be 0 or 1", name, value));
    return {};
  }
  if (name == "aperture_um") {
    const auto& t = options_.aperture_um;
    if (std::find(t.begin(), t.end(), value) == t.end())
      return error(Errc::out_of_range, fmt::format("aperture_um: value {} um is not one of the "
                                                   "fitted apertures {} um",
                                                   value, fmt::join(t, ", ")));
    return {};
  }
  if (const ParamSpec* spec = find_param_spec(name))
    if (auto st = validate_param(*spec, value); st)
      return Error(st.code, fmt::format("{}: {}", this->name(), st.message()));
  return {};
}

core::Result<double> RemconColumn::get(std::string_view name) {
  const Mapping* m = find_mapping(name);
  if (!m)
    return error(Errc::not_found, fmt::format("'{}' is not a column parameter (the column sets {})",
                                              name, fmt::join(params(), ", ")));
  const std::string what = fmt::format("reading {}", name);
  if (m->kind == Kind::blank && !options_.blank_query) {
    if (blanked_shadow_) return *blanked_shadow_;
    return error(Errc::failed_precondition,
                 "blanked: this RemCon has no BBL?, so blanking reads only after it was set here");
  }
  auto v = query(std::string(m->get_cmd), what, m->kind == Kind::stigmator ? 2 : 1);
  if (!v) return v.error();
  switch (m->kind) {
    case Kind::stigmator:
      return (*v)[name == "stigmator_x" ? 0 : 1];
    case Kind::rotation: {
      const double deg = std::fmod((*v)[0], 360.0);
      return deg > 180.0 ? deg - 360.0 : deg;
    }
    case Kind::aperture: {
      const double index = (*v)[0];
      const auto& t = options_.aperture_um;
      if (index != std::floor(index) || index < 1 || index > static_cast<double>(t.size()))
        return error(Errc::protocol_error,
                     fmt::format("'APR?' answered aperture {}, outside the aperture table 1..{}",
                                 index, t.size()));
      return t[static_cast<std::size_t>(index) - 1];
    }
    default:
      return (*v)[0] / m->scale;
  }
}

core::Status RemconColumn::set(std::string_view name, double value) {
  const Mapping* m = find_mapping(name);
  if (!m)
    return error(Errc::not_found, fmt::format("'{}' is not a column parameter (the column sets {})",
                                              name, fmt::join(params(), ", ")));
  if (auto st = check_value(name, value); st) return st;
  const auto* spec = find_param_spec(name);
  const std::string what =
      fmt::format("{} = {}{}", name, remcon::format_number(value), spec ? " " + spec->unit : "");
  auto send = [&](const std::string& cmd) -> core::Status {
    auto r = command(cmd, what);
    return r ? core::Status{} : r.error();
  };
  switch (m->kind) {
    case Kind::eht:
      return set_eht(value);
    case Kind::stigmator:
      return set_stigmator(name, value);
    case Kind::rotation: {
      const double wire = std::fmod(value + 360.0, 360.0);  // RemCon32 turns 0..360 degrees
      if (auto st = send("SRO " + remcon::format_number(wire)); st) return st;
      return send(value != 0 ? "SRON 1" : "SRON 0");  // SRON cannot be read back
    }
    case Kind::aperture: {
      const auto& t = options_.aperture_um;
      const auto index = std::find(t.begin(), t.end(), value) - t.begin() + 1;
      return send(fmt::format("APER {}", index));
    }
    case Kind::blank: {
      auto st = send(fmt::format("BBLK {}", value != 0 ? 1 : 0));
      if (!st) blanked_shadow_ = value;
      return st;
    }
    case Kind::plain:
      break;
  }
  return send(fmt::format("{} {}", m->set_cmd, remcon::format_number(value * m->scale)));
}

core::Status RemconColumn::set_eht(double kv) {
  const std::string what = fmt::format("beam_kv = {} kV", remcon::format_number(kv));
  if (auto r = command("EHT " + remcon::format_number(kv), what); !r) return r.error();
  // EHT? reads the actual high voltage, which ramps for seconds: poll it (busy polling).
  const auto deadline = Clock::now() + options_.eht_settle_timeout;
  for (;;) {
    auto v = query("EHT?", "waiting for beam_kv", 1);
    if (!v) return v.error();
    const double actual = (*v)[0];
    if (std::abs(actual - kv) <= options_.eht_tolerance_kv) return {};
    if (Clock::now() >= deadline)
      return error(Errc::timeout,
                   fmt::format("EHT did not reach {} kV within {} ms (it reads {} kV)",
                               remcon::format_number(kv), options_.eht_settle_timeout.count(),
                               remcon::format_number(actual)));
    std::this_thread::sleep_for(options_.eht_poll_interval);
  }
}

core::Status RemconColumn::set_stigmator(std::string_view name, double value) {
  // STIM sets both axes at once: keep the other axis where the column has it.
  auto v = query("STI?", fmt::format("reading the stigmators to set {}", name), 2);
  if (!v) return v.error();
  const double x = name == "stigmator_x" ? value : (*v)[0];
  const double y = name == "stigmator_y" ? value : (*v)[1];
  auto r = command(fmt::format("STIM {} {}", remcon::format_number(x), remcon::format_number(y)),
                   fmt::format("{} = {} %", name, remcon::format_number(value)));
  return r ? core::Status{} : r.error();
}

core::Result<std::unique_ptr<RemconColumn>> make_remcon_column(std::string_view spec,
                                                               RemconOptions options) {
  constexpr std::string_view kSerial = "remcon:";
  constexpr std::string_view kTcp = "remcon-tcp:";
  if (spec.starts_with(kSerial) && spec.size() > kSerial.size()) {
    SerialConfig cfg;
    cfg.baud = 9600;
    cfg.flow = FlowControl::none;
    return std::make_unique<RemconColumn>(
        make_asio_serial_line(std::string(spec.substr(kSerial.size())), cfg), std::move(options));
  }
  if (spec.starts_with(kTcp)) {
    const std::string_view rest = spec.substr(kTcp.size());
    const auto colon = rest.rfind(':');
    unsigned port = 0;
    if (colon != std::string_view::npos && colon > 0) {
      const std::string_view p = rest.substr(colon + 1);
      auto [end, ec] = std::from_chars(p.data(), p.data() + p.size(), port);
      if (ec == std::errc() && end == p.data() + p.size() && port > 0 && port <= 65535)
        return std::make_unique<RemconColumn>(
            make_tcp_serial_line(std::string(rest.substr(0, colon)),
                                 static_cast<unsigned short>(port)),
            std::move(options));
    }
  }
  return Error(
      Errc::invalid_argument,
      fmt::format("column '{}': expected remcon:/dev/ttyS0 or remcon-tcp:HOST:PORT", spec));
}

}  // namespace semservo::hw
