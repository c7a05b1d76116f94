// The device-free planning of the comedi DAQ: ranges, commands, periods, buffers, conversions.
#include "semservo/hw/comedi_plan.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

namespace semservo::hw {

using core::Errc;
using core::Error;

namespace {

constexpr unsigned kMaxU32 = std::numeric_limits<std::uint32_t>::max();

std::size_t whole_scans(std::size_t values, std::size_t per_scan) {
  return per_scan == 0 ? 0 : values / per_scan * per_scan;
}

bool is_volt_range(const AnalogRangeV& r) { return std::isfinite(r.min_v) && r.max_v > r.min_v; }

core::Status check_channels(const std::vector<int>& channels, const ComediSubdevice& sub,
                            const std::string& what, const std::string& label) {
  if (sub.index < 0) return {Errc::not_found, fmt::format("{}: the board has no {}", label, what)};
  for (const int c : channels)
    if (c < 0 || c >= sub.n_channels)
      return {Errc::invalid_argument,
              fmt::format("{}: no {} channel {} (the board has {}: 0..{})", label, what, c,
                          sub.n_channels, sub.n_channels - 1)};
  return {};
}

double period_at(const std::vector<double>& by_channels, std::size_t n) {
  return n < by_channels.size() ? by_channels[n] : 0.0;
}

}  // namespace

double ComediPolynomial::operator()(double x) const {
  double value = 0, term = 1;
  for (unsigned i = 0; i <= order && i < 4; ++i) {
    value += coefficients[i] * term;
    term *= x - expansion_origin;
  }
  return value;
}

std::string ComediBoard::label() const {
  return fmt::format("comedi {} ({}) on {}", driver.empty() ? "?" : driver,
                     board_name.empty() ? "?" : board_name, path);
}

core::Result<int> choose_comedi_range(const std::vector<AnalogRangeV>& ranges, AnalogRangeV want,
                                      const std::string& what) {
  if (!(want.max_v > want.min_v) || !std::isfinite(want.min_v) || !std::isfinite(want.max_v))
    return Error{Errc::invalid_argument,
                 fmt::format("{}: wanted range [{}, {}] V is empty", what, want.min_v, want.max_v)};
  int best = -1;
  const AnalogRangeV* widest = nullptr;
  for (std::size_t i = 0; i < ranges.size(); ++i) {
    const AnalogRangeV& r = ranges[i];
    if (!is_volt_range(r)) continue;
    if (!widest || r.max_v - r.min_v > widest->max_v - widest->min_v) widest = &r;
    if (r.min_v > want.min_v || r.max_v < want.max_v) continue;
    if (best < 0 || r.max_v - r.min_v < ranges[best].max_v - ranges[best].min_v)
      best = static_cast<int>(i);
  }
  if (best >= 0) return best;
  if (!widest) return Error{Errc::not_found, fmt::format("{}: no range in volts", what)};
  return Error{Errc::out_of_range,
               fmt::format("{}: no range covers [{}, {}] V (the widest is [{}, {}] V)", what,
                           want.min_v, want.max_v, widest->min_v, widest->max_v)};
}

core::Result<unsigned> probe_comedi_period(const ComediGenericTimed& timed, unsigned nchan,
                                           unsigned period_ns, const std::string& what,
                                           int retries) {
  const auto cmd = timed(nchan, period_ns);
  unsigned got = 0;
  if (cmd && cmd->scan_begin_src == comedi_const::trig_timer) {
    got = cmd->scan_begin_arg;
  } else if (cmd && cmd->scan_begin_src == comedi_const::trig_follow &&
             cmd->convert_src == comedi_const::trig_timer) {
    got = cmd->convert_arg * nchan;  // a scan of timed conversions
  } else {
    return Error{Errc::unimplemented,
                 fmt::format("{}: no timed command with {} channel(s)", what, nchan)};
  }
  if (got != period_ns && retries > 0)
    return probe_comedi_period(timed, nchan, got, what, retries - 1);
  return got;
}

core::Result<unsigned> probe_comedi_min_period(const ComediGenericTimed& timed, unsigned nchan,
                                               const std::string& what) {
  return probe_comedi_period(timed, nchan, 1, what);
}

core::Result<unsigned> probe_comedi_max_period(const ComediGenericTimed& timed, unsigned nchan,
                                               const std::string& what) {
  auto min = probe_comedi_min_period(timed, nchan, what);
  if (!min) return min;
  return probe_comedi_period(timed, nchan, kMaxU32 - *min, what);
}

core::Result<unsigned> probe_comedi_period_quantum(const ComediGenericTimed& timed, unsigned nchan,
                                                   const std::string& what) {
  auto min = probe_comedi_min_period(timed, nchan, what);
  if (!min) return min;
  constexpr unsigned kSpan = 1u << 20;  // a tick longer than ~1 ms is no timer
  unsigned lo = *min, hi = *min + kSpan;
  auto top = probe_comedi_period(timed, nchan, hi, what);
  if (!top) return top;
  if (*top <= *min)
    return Error{Errc::protocol_error,
                 fmt::format("{}: every period up to {} ns rounds to {} ns", what, hi, *min)};
  while (hi - lo > 1) {  // invariant: lo rounds to min, hi above it
    const unsigned mid = lo + (hi - lo) / 2;
    auto p = probe_comedi_period(timed, nchan, mid, what);
    if (!p) return p;
    (*p > *min ? hi : lo) = mid;
  }
  auto next = probe_comedi_period(timed, nchan, hi, what);
  if (!next) return next;
  return *next - *min;
}

std::size_t comedi_command_scan_cap(std::size_t device_max_scans, std::size_t bytes_per_scan) {
  const std::size_t memory =
      comedi_const::max_command_bytes / std::max<std::size_t>(1, bytes_per_scan);
  return std::min(device_max_scans, memory);
}

core::Result<ComediBufferPlan> plan_comedi_buffers(const ComediBoard& board, std::size_t n_ao,
                                                   std::size_t n_ai) {
  ComediBufferPlan plan;
  if (!board.is_comedi_test() && n_ao > 0) {
    const std::size_t ao_values = board.ao.buffer_bytes / board.ao.sample_bytes();
    plan.preload_ao_values = whole_scans(ao_values, n_ao);
    if (plan.preload_ao_values == 0)
      return Error{Errc::failed_precondition,
                   fmt::format("{}: the AO buffer ({} bytes) holds no whole scan of {} channels",
                               board.label(), board.ao.buffer_bytes, n_ao)};
    plan.write_chunk_values = std::max(n_ao, whole_scans(plan.preload_ao_values / 2, n_ao));
  }
  const std::size_t ai_bytes = std::min(board.ai.buffer_bytes / 2, comedi_const::max_command_bytes);
  plan.read_chunk_values = whole_scans(ai_bytes / board.ai.sample_bytes(), n_ai);
  if (plan.read_chunk_values == 0)
    return Error{Errc::failed_precondition,
                 fmt::format("{}: the AI buffer ({} bytes) holds no whole scan of {} channels",
                             board.label(), board.ai.buffer_bytes, n_ai)};
  return plan;
}

core::Result<double> comedi_shortest_ao_period_ns(const ComediBoard& board, std::size_t n_ao,
                                                  std::size_t n_ai, int ai_per_ao) {
  const double min_ai = period_at(board.min_ai_period_ns, n_ai);
  if (!(min_ai > 0))
    return Error{Errc::unimplemented,
                 fmt::format("{}: no timed AI command with {} channel(s)", board.label(), n_ai)};
  double ai = min_ai;
  if (!board.is_comedi_test() && n_ao > 0) {
    const double min_ao = period_at(board.min_ao_period_ns, n_ao);
    if (!(min_ao > 0))
      return Error{Errc::unimplemented,
                   fmt::format("{}: no timed AO command with {} channel(s)", board.label(), n_ao)};
    ai = std::max(ai, min_ao / ai_per_ao);
  }
  const double q = std::max(1.0, board.period_quantum_ns);
  return std::ceil(ai / q - 1e-9) * q * ai_per_ao;
}

namespace {

ComediCmd timed_cmd(unsigned subdev, unsigned period_ns, const std::vector<int>& channels,
                    int range_index, unsigned aref, std::size_t stop_count) {
  ComediCmd c;
  c.subdev = subdev;
  c.scan_begin_src = comedi_const::trig_timer;
  c.scan_begin_arg = period_ns;
  c.scan_end_src = comedi_const::trig_count;
  c.scan_end_arg = static_cast<unsigned>(channels.size());
  c.stop_src = stop_count > 0 ? comedi_const::trig_count : comedi_const::trig_none;
  c.stop_arg = static_cast<unsigned>(stop_count);
  for (const int ch : channels)
    c.chanlist.push_back(
        comedi_cr_pack(static_cast<unsigned>(ch), static_cast<unsigned>(range_index), aref));
  return c;
}

}  // namespace

ComediCmd make_comedi_ai_cmd(const ComediBoard& board, const DaqStreamConfig& cfg, int range_index,
                             unsigned ai_period_ns) {
  ComediCmd c =
      timed_cmd(static_cast<unsigned>(board.ai.index), ai_period_ns, cfg.ai_channels, range_index,
                comedi_const::aref_diff, cfg.ao_samples * static_cast<std::size_t>(cfg.ai_per_ao));
  c.start_src = board.is_comedi_test() ? comedi_const::trig_now : comedi_const::trig_int;
  c.start_arg = 0;
  // Conversions inside a scan as fast as the board goes (the driver rounds it to its own).
  c.convert_src = comedi_const::trig_timer;
  c.convert_arg = 0;
  return c;
}

ComediCmd make_comedi_ao_cmd(const ComediBoard& board, const DaqStreamConfig& cfg, int range_index,
                             unsigned ao_period_ns) {
  ComediCmd c = timed_cmd(static_cast<unsigned>(board.ao.index), ao_period_ns, cfg.ao_channels,
                          range_index, comedi_const::aref_ground, cfg.ao_samples);
  c.flags = comedi_const::cmdf_write;
  c.start_src = comedi_const::trig_ext;
  c.start_arg = comedi_const::ni_ai_start1;
  c.convert_src = comedi_const::trig_now;  // all AO channels of a scan update together
  c.convert_arg = 0;
  return c;
}

namespace {

core::Status check_stream_shape(const ComediBoard& board, const DaqStreamConfig& want) {
  const std::string label = board.label();
  if (want.ai_channels.empty())
    return {Errc::invalid_argument, label + ": the stream needs at least one AI channel"};
  if (auto st = check_channels(want.ai_channels, board.ai, "AI", label)) return st;
  if (!board.is_comedi_test()) {
    if (want.ao_channels.empty())
      return {Errc::invalid_argument, label + ": the stream needs at least one AO channel"};
    if (auto st = check_channels(want.ao_channels, board.ao, "AO", label)) return st;
  }
  if (want.ai_per_ao < 1 || want.ai_per_ao > comedi_const::max_oversampling)
    return {Errc::out_of_range, fmt::format("{}: oversampling {} AI scans per AO sample outside "
                                            "1..{}",
                                            label, want.ai_per_ao, comedi_const::max_oversampling)};
  if (!std::isfinite(want.ao_period_ns) || want.ao_period_ns <= 0)
    return {Errc::invalid_argument,
            fmt::format("{}: AO period {} ns is not a positive time", label, want.ao_period_ns)};
  if (!board.is_comedi_test() && want.ao_samples == 1)
    return {Errc::invalid_argument,
            label + ": a one-sample AO command never ends on NI boards; hold a point with park()"};
  return {};
}

// The rounded periods, or the limit the wanted dwell breaks.
core::Status choose_periods(const ComediBoard& board, const DaqStreamConfig& want,
                            ComediStreamPlan& plan) {
  const std::string label = board.label();
  const std::size_t n_ao = board.is_comedi_test() ? 0 : want.ao_channels.size();
  const std::size_t n_ai = want.ai_channels.size();
  const int osr = want.ai_per_ao;
  auto shortest = comedi_shortest_ao_period_ns(board, n_ao, n_ai, osr);
  if (!shortest) return shortest.error();
  plan.shortest_ao_period_ns = *shortest;
  const double q = std::max(1.0, board.period_quantum_ns);
  const double ai = std::round(want.ao_period_ns / osr / q) * q;
  if (ai * osr < *shortest - 1e-6)
    return {Errc::out_of_range,
            fmt::format("{}: dwell {} ns too short for {} AI scan(s) per AO sample with {} AI and "
                        "{} AO channel(s); the shortest possible dwell is {} ns (AI scan >= {} "
                        "ns, AO sample >= {} ns, in {} ns steps)",
                        label, want.ao_period_ns, osr, n_ai, n_ao, *shortest,
                        period_at(board.min_ai_period_ns, n_ai),
                        period_at(board.min_ao_period_ns, n_ao), q)};
  const double longest = board.max_ao_period_ns > 0 ? board.max_ao_period_ns : double{kMaxU32};
  if (ai * osr > longest)
    return {Errc::out_of_range,
            fmt::format("{}: dwell {} ns longer than the AO timer's longest period, {} ns", label,
                        want.ao_period_ns, longest)};
  plan.ai_period_ns = ai;
  plan.config.ao_period_ns = ai * osr;
  return {};
}

core::Status check_stream_length(const ComediBoard& board, const ComediStreamPlan& plan) {
  const DaqStreamConfig& cfg = plan.config;
  if (cfg.ao_samples == 0) return {};
  const std::size_t scans = cfg.ao_samples * static_cast<std::size_t>(cfg.ai_per_ao);
  const std::size_t cap =
      comedi_command_scan_cap(board.max_command_scans > 0 ? board.max_command_scans : kMaxU32,
                              cfg.ai_channels.size() * board.ai.sample_bytes());
  if (cfg.ao_samples > kMaxU32 ||
      scans / static_cast<std::size_t>(cfg.ai_per_ao) != cfg.ao_samples || scans > cap)
    return {Errc::out_of_range,
            fmt::format("{}: {} AO samples x {} = {} AI scans exceed one command's longest, {} "
                        "scans (device limit, 64 MiB); stream open-ended (ao_samples = 0) "
                        "and stop() after reading",
                        board.label(), cfg.ao_samples, cfg.ai_per_ao, scans, cap)};
  return {};
}

}  // namespace

core::Result<ComediStreamPlan> plan_comedi_stream(const ComediBoard& board,
                                                  const DaqStreamConfig& want) {
  if (auto st = check_stream_shape(board, want)) return st;
  ComediStreamPlan plan;
  plan.config = want;
  auto ai_range = choose_comedi_range(board.ai.ranges, want.ai_range, board.label() + " AI");
  if (!ai_range) return ai_range.error();
  plan.ai_range_index = *ai_range;
  if (board.ao.index >= 0) {
    auto ao_range = choose_comedi_range(board.ao.ranges, want.ao_range, board.label() + " AO");
    if (!ao_range) return ao_range.error();
    plan.ao_range_index = *ao_range;
  }
  if (auto st = choose_periods(board, want, plan)) return st;
  if (auto st = check_stream_length(board, plan)) return st;
  plan.config.ai_range = board.ai.ranges[plan.ai_range_index];
  if (plan.ao_range_index >= 0) plan.config.ao_range = board.ao.ranges[plan.ao_range_index];
  plan.ai_cmd = make_comedi_ai_cmd(board, plan.config, plan.ai_range_index,
                                   static_cast<unsigned>(plan.ai_period_ns));
  if (!board.is_comedi_test())
    plan.ao_cmd = make_comedi_ao_cmd(board, plan.config, plan.ao_range_index,
                                     static_cast<unsigned>(plan.config.ao_period_ns));
  auto buffers = plan_comedi_buffers(board, board.is_comedi_test() ? 0 : want.ao_channels.size(),
                                     want.ai_channels.size());
  if (!buffers) return buffers.error();
  plan.buffers = *buffers;
  return plan;
}

std::string describe_comedi_cmd_change(const ComediCmd& a, const ComediCmd& b) {
  std::string out;
  auto field = [&](const char* name, unsigned x, unsigned y) {
    if (x != y) out += fmt::format("{}{} {} -> {}", out.empty() ? "" : ", ", name, x, y);
  };
  field("flags", a.flags, b.flags);
  field("start_src", a.start_src, b.start_src);
  field("start_arg", a.start_arg, b.start_arg);
  field("scan_begin_src", a.scan_begin_src, b.scan_begin_src);
  field("scan_begin_arg", a.scan_begin_arg, b.scan_begin_arg);
  field("convert_src", a.convert_src, b.convert_src);
  field("convert_arg", a.convert_arg, b.convert_arg);
  field("scan_end_src", a.scan_end_src, b.scan_end_src);
  field("scan_end_arg", a.scan_end_arg, b.scan_end_arg);
  field("stop_src", a.stop_src, b.stop_src);
  field("stop_arg", a.stop_arg, b.stop_arg);
  if (a.chanlist != b.chanlist) out += std::string(out.empty() ? "" : ", ") + "chanlist";
  return out.empty() ? "nothing" : out;
}

void ComediConverter::set_calibration(std::optional<ComediPolynomial> to_volts,
                                      std::optional<ComediPolynomial> from_volts) {
  to_volts_poly_ = to_volts;
  from_volts_poly_ = from_volts;
}

double ComediConverter::to_volts(std::uint32_t raw) const {
  if (to_volts_poly_) return (*to_volts_poly_)(raw);
  return range_.min_v + (range_.max_v - range_.min_v) * raw / maxdata_;
}

std::uint32_t ComediConverter::from_volts(double v) const {
  const double code = from_volts_poly_
                          ? (*from_volts_poly_)(v)
                          : (v - range_.min_v) / (range_.max_v - range_.min_v) * maxdata_;
  if (!(code > 0)) return 0;  // NaN too
  if (code >= maxdata_) return maxdata_;
  return static_cast<std::uint32_t>(std::lround(code));
}

void encode_comedi_samples(std::span<const float> volts,
                           const std::vector<ComediConverter>& per_channel,
                           std::size_t sample_bytes, std::span<std::byte> out) {
  const std::size_t n = per_channel.size();
  for (std::size_t i = 0; i < volts.size(); ++i) {
    const std::uint32_t raw = per_channel[i % n].from_volts(volts[i]);
    if (sample_bytes == 4) {
      std::memcpy(out.data() + 4 * i, &raw, 4);
    } else {
      const auto s = static_cast<std::uint16_t>(raw);
      std::memcpy(out.data() + 2 * i, &s, 2);
    }
  }
}

void decode_comedi_samples(std::span<const std::byte> in,
                           const std::vector<ComediConverter>& per_channel,
                           std::size_t sample_bytes, std::span<float> out) {
  const std::size_t n = per_channel.size();
  for (std::size_t i = 0; i < out.size(); ++i) {
    std::uint32_t raw = 0;
    if (sample_bytes == 4) {
      std::memcpy(&raw, in.data() + 4 * i, 4);
    } else {
      std::uint16_t s = 0;
      std::memcpy(&s, in.data() + 2 * i, 2);
      raw = s;
    }
    out[i] = static_cast<float>(per_channel[i % n].to_volts(raw));
  }
}

std::chrono::milliseconds comedi_timeout(double expected_ns) {
  const double ms = 1.1 * std::max(0.0, expected_ns) * 1e-6 + 100.0;
  return std::chrono::milliseconds(static_cast<long long>(std::ceil(ms - 1e-9)));
}

}  // namespace semservo::hw
