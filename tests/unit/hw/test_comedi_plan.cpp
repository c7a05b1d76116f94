// The comedi DAQ without a device: range choice, the AI/AO command pair, period quantisation
// and probing, buffer planning, raw <-> volts, the comedi_test special case; and the device
// class failing cleanly where no board exists.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "semservo/hw/comedi_daq.hpp"
#include "semservo/hw/comedi_plan.hpp"

using namespace semservo;
using hw::AnalogRangeV;
using hw::ComediBoard;
using hw::ComediCmd;
using hw::DaqStreamConfig;
namespace cc = hw::comedi_const;

namespace {

std::vector<AnalogRangeV> bipolar(std::initializer_list<double> spans) {
  std::vector<AnalogRangeV> out;
  for (const double s : spans) out.push_back({-s, s});
  return out;
}

// A board's timer as comedi_get_cmd_generic_timed answers for it: the request rounded to the
// nearest tick, clamped to the fastest period for that many channels and to the longest.
struct TimerModel {
  std::vector<unsigned> min_ns;  // index: channel count
  unsigned quantum_ns = 50;
  unsigned max_ns = 0xFFFFFFFFu;
  int calls = 0;
  hw::ComediGenericTimed fn() {
    return [this](unsigned n, unsigned p) -> std::optional<ComediCmd> {
      ++calls;
      if (n >= min_ns.size() || min_ns[n] == 0) return std::nullopt;
      const unsigned long long q = quantum_ns;
      unsigned long long r = (static_cast<unsigned long long>(p) + q / 2) / q * q;
      r = std::clamp<unsigned long long>(r, min_ns[n], max_ns);
      ComediCmd c;
      c.scan_begin_src = cc::trig_timer;
      c.scan_begin_arg = static_cast<unsigned>(r);
      return c;
    };
  }
};

ComediBoard board(std::string driver, std::string name, hw::ComediSubdevice ai,
                  hw::ComediSubdevice ao) {
  ComediBoard b;
  b.path = "/dev/comedi0";
  b.driver = std::move(driver);
  b.board_name = std::move(name);
  b.ai = std::move(ai);
  b.ao = std::move(ao);
  return b;
}

// NI PCI-6251 as Odemis measured it: AI 1.25 MS/s on one channel, 1 MS/s aggregate; AO
// 2.86 MS/s on one channel, 2 MS/s on two; 50 ns ticks; longest AO period 2^24 ticks (0.84 s);
// 16-bit AO, AI in 32-bit samples (ni_pcimio M series), 2^24-sample commands.
ComediBoard ni_6251() {
  ComediBoard b =
      board("ni_pcimio", "pci-6251",
            {0, 16, 65535, cc::sdf_lsampl | cc::sdf_soft_calibrated,
             bipolar({10, 5, 2, 1, 0.5, 0.2, 0.1}), std::size_t{1} << 20},
            {1, 2, 65535, cc::sdf_soft_calibrated, bipolar({10, 5}), std::size_t{64} << 10});
  b.min_ai_period_ns = {0, 800, 2000, 3000, 4000};
  b.min_ao_period_ns = {0, 350, 500};
  b.max_ao_period_ns = 50.0 * (1 << 24);
  b.period_quantum_ns = 50;
  b.max_command_scans = std::size_t{1} << 24;
  return b;
}

// NI PCIe-6361 (semnidaq's figures): AI 2 MS/s on one channel, 1 MS/s on several (about 1.4 and
// 1.8 us for three and four), AO 2.857 MS/s, 10 ns ticks, a 32-bit AO timer.
ComediBoard ni_6361() {
  ComediBoard b = ni_6251();
  b.board_name = "pcie-6361";
  b.ai.flags = cc::sdf_lsampl;
  b.ao.flags = 0;
  b.min_ai_period_ns = {0, 500, 1000, 1400, 1800};
  b.min_ao_period_ns = {0, 350, 350};
  b.period_quantum_ns = 10;
  b.max_ao_period_ns = 4294967290.0;
  return b;
}

// The comedi_test kernel driver: 8 AI and 8 AO channels, 16-bit, +-10 V and +-5 V, whole-us
// periods; AO never reaches the AI stream.
ComediBoard comedi_test() {
  const hw::ComediSubdevice sub{0, 8, 65535, 0, bipolar({10, 5}), std::size_t{64} << 10};
  hw::ComediSubdevice ao = sub;
  ao.index = 1;
  ComediBoard b = board("comedi_test", "comedi_test", sub, ao);
  b.min_ai_period_ns = {0, 1000, 2000, 3000};
  b.period_quantum_ns = 1000;
  b.max_command_scans = 0xFFFFFFFFu;
  return b;
}

DaqStreamConfig stream(double dwell_ns, int osr, std::size_t n = 512 * 512) {
  DaqStreamConfig c;
  c.ao_period_ns = dwell_ns;
  c.ai_per_ao = osr;
  c.ao_samples = n;
  return c;
}

bool contains(const std::string& s, const std::string& part) {
  return s.find(part) != std::string::npos;
}

}  // namespace

TEST_CASE("comedi range choice takes the tightest range covering the wanted span", "[comedi]") {
  const auto ranges = bipolar({10, 5, 2, 1, 0.5, 0.2, 0.1});
  CHECK(*hw::choose_comedi_range(ranges, {-10, 10}, "AI") == 0);
  CHECK(*hw::choose_comedi_range(ranges, {-4.85, 4.85}, "AI") == 1);
  CHECK(*hw::choose_comedi_range(ranges, {-1, 1}, "AI") == 3);  // exact fit wins
  CHECK(*hw::choose_comedi_range(ranges, {0, 0.15}, "AI") == 5);
  CHECK(*hw::choose_comedi_range(ranges, {-0.05, 0.05}, "AI") == 6);
  // Order of the table does not matter, only the span.
  CHECK(*hw::choose_comedi_range(bipolar({1, 10, 5}), {-3, 3}, "AO") == 2);
  // A range not in volts (NaN) is never chosen.
  std::vector<AnalogRangeV> mixed = {{std::nan(""), std::nan("")}, {-10, 10}};
  CHECK(*hw::choose_comedi_range(mixed, {-1, 1}, "AO") == 1);

  auto wide = hw::choose_comedi_range(ranges, {-12, 12}, "comedi /dev/comedi0 AO");
  REQUIRE_FALSE(wide.ok());
  CHECK(wide.error().code == core::Errc::out_of_range);
  CHECK(contains(wide.error().message(), "comedi /dev/comedi0 AO"));
  CHECK(contains(wide.error().message(), "[-12, 12]"));
  CHECK(contains(wide.error().message(), "widest is [-10, 10]"));
  CHECK_FALSE(hw::choose_comedi_range(ranges, {1, 1}, "AI").ok());
  CHECK_FALSE(hw::choose_comedi_range({}, {-1, 1}, "AI").ok());
}

TEST_CASE("comedi AI command on an NI 6251: internal start, AI period, differential, N x OSR",
          "[comedi]") {
  auto cfg = stream(8000, 4, 1000);
  cfg.ai_channels = {1, 2};  // SE on AI1 (Odemis' wiring), BSE on AI2
  cfg.ai_range = {-5, 5};
  auto plan = hw::plan_comedi_stream(ni_6251(), cfg);
  INFO(plan.error().message());
  REQUIRE(plan.ok());
  const ComediCmd& ai = plan->ai_cmd;
  CHECK(ai.subdev == 0u);
  CHECK(ai.start_src == cc::trig_int);
  CHECK(ai.start_arg == 0u);
  CHECK(ai.scan_begin_src == cc::trig_timer);
  CHECK(ai.scan_begin_arg == 2000u);  // 8000 ns / 4
  CHECK(ai.convert_src == cc::trig_timer);
  CHECK(ai.scan_end_src == cc::trig_count);
  CHECK(ai.scan_end_arg == 2u);
  CHECK(ai.stop_src == cc::trig_count);
  CHECK(ai.stop_arg == 4000u);  // 1000 AO samples x 4
  CHECK(ai.flags == 0u);
  REQUIRE(ai.chanlist.size() == 2);
  CHECK(ai.chanlist[0] == hw::comedi_cr_pack(1, 1, cc::aref_diff));
  CHECK(ai.chanlist[1] == hw::comedi_cr_pack(2, 1, cc::aref_diff));
  CHECK(plan->ai_range_index == 1);
  CHECK(plan->config.ai_range.max_v == 5.0);
  CHECK(plan->ai_period_ns == 2000.0);
}

TEST_CASE("comedi AO command on an NI 6251 starts on the AI start, one scan per dwell",
          "[comedi]") {
  auto cfg = stream(2000, 2, 512 * 512);
  cfg.ao_range = {-4.85, 3.64};  // Zeiss example limits; +-5 V covers both
  auto plan = hw::plan_comedi_stream(ni_6251(), cfg);
  REQUIRE(plan.ok());
  REQUIRE(plan->ao_cmd.has_value());
  const ComediCmd& ao = *plan->ao_cmd;
  CHECK(ao.subdev == 1u);
  CHECK(ao.flags == cc::cmdf_write);
  CHECK(ao.start_src == cc::trig_ext);
  CHECK(ao.start_arg == 18u);  // NI "AI START1"
  CHECK(ao.scan_begin_src == cc::trig_timer);
  CHECK(ao.scan_begin_arg == 2000u);
  CHECK(ao.convert_src == cc::trig_now);
  CHECK(ao.scan_end_src == cc::trig_count);
  CHECK(ao.scan_end_arg == 2u);
  CHECK(ao.stop_src == cc::trig_count);
  CHECK(ao.stop_arg == 512u * 512u);
  REQUIRE(ao.chanlist.size() == 2);
  CHECK(ao.chanlist[0] == hw::comedi_cr_pack(0, 1, cc::aref_ground));
  CHECK(ao.chanlist[1] == hw::comedi_cr_pack(1, 1, cc::aref_ground));
  CHECK(plan->ao_range_index == 1);
  // AO and AI stay locked: one AO sample is exactly ai_per_ao AI scans.
  CHECK(plan->ai_cmd.scan_begin_arg * 2 == ao.scan_begin_arg);
  CHECK(plan->ai_cmd.stop_arg == 2 * ao.stop_arg);
}

TEST_CASE("comedi open-ended streams stop on cancel only", "[comedi]") {
  auto plan = hw::plan_comedi_stream(ni_6361(), stream(1000, 2, 0));
  REQUIRE(plan.ok());
  CHECK(plan->ai_cmd.stop_src == cc::trig_none);
  CHECK(plan->ai_cmd.stop_arg == 0u);
  CHECK(plan->ao_cmd->stop_src == cc::trig_none);
}

TEST_CASE("comedi periods are rounded to the board's tick, AO a whole multiple of AI", "[comedi]") {
  // 6251, 50 ns ticks: 2030 / 2 = 1015 -> 1000 ns AI, 2000 ns AO.
  auto a = hw::plan_comedi_stream(ni_6251(), stream(2030, 2));
  REQUIRE(a.ok());
  CHECK(a->ai_period_ns == 1000.0);
  CHECK(a->config.ao_period_ns == 2000.0);
  // 1040 / 1 -> 1050 (nearest tick).
  auto b = hw::plan_comedi_stream(ni_6251(), stream(1040, 1));
  REQUIRE(b.ok());
  CHECK(b->config.ao_period_ns == 1050.0);
  // 6361, 10 ns ticks: 2033 / 3 = 677.7 -> 680, AO 2040.
  auto c = hw::plan_comedi_stream(ni_6361(), stream(2033, 3));
  REQUIRE(c.ok());
  CHECK(c->ai_period_ns == 680.0);
  CHECK(c->config.ao_period_ns == 2040.0);
  for (const auto* p : {&*a, &*b, &*c}) {
    CHECK(std::fmod(p->ai_period_ns, 10.0) == 0.0);
    CHECK(p->config.ao_period_ns == p->ai_period_ns * p->config.ai_per_ao);
  }
}

TEST_CASE("comedi refuses a dwell too short, naming the shortest possible", "[comedi]") {
  // 6251, one SE channel, no oversampling: AI needs 800 ns, two AO 500 ns -> 800 ns.
  auto s1 = hw::comedi_shortest_ao_period_ns(ni_6251(), 2, 1, 1);
  REQUIRE(s1.ok());
  CHECK(*s1 == 800.0);
  auto too_short = hw::plan_comedi_stream(ni_6251(), stream(600, 1));
  REQUIRE_FALSE(too_short.ok());
  CHECK(too_short.error().code == core::Errc::out_of_range);
  CHECK(contains(too_short.error().message(), "shortest possible dwell is 800 ns"));
  CHECK(contains(too_short.error().message(), "pci-6251"));
  // The named dwell is the true limit: it passes, one tick less fails.
  CHECK(hw::plan_comedi_stream(ni_6251(), stream(800, 1)).ok());
  CHECK_FALSE(hw::plan_comedi_stream(ni_6251(), stream(750, 1)).ok());

  // 4x oversampling on two AI channels: 4 x 2000 ns.
  auto cfg = stream(5000, 4);
  cfg.ai_channels = {0, 1};
  auto osr = hw::plan_comedi_stream(ni_6251(), cfg);
  REQUIRE_FALSE(osr.ok());
  CHECK(contains(osr.error().message(), "shortest possible dwell is 8000 ns"));
  cfg.ao_period_ns = 8000;
  CHECK(hw::plan_comedi_stream(ni_6251(), cfg).ok());

  // 6361: AO (350 ns) allows less than the 6251; one AI at 500 ns -> 500 ns; with 8x
  // oversampling of one channel it is 8 x 500.
  CHECK(*hw::comedi_shortest_ao_period_ns(ni_6361(), 2, 1, 1) == 500.0);
  CHECK(*hw::comedi_shortest_ao_period_ns(ni_6361(), 2, 1, 8) == 4000.0);
  // When AO is the slower side the AI period grows to a tick above min_ao / osr: a board with
  // AI 100 ns and AO 350 ns at 2x needs AI 180 ns (175 rounded up to 10 ns), dwell 360 ns.
  auto fast_ai = ni_6361();
  fast_ai.min_ai_period_ns = {0, 100};
  CHECK(*hw::comedi_shortest_ao_period_ns(fast_ai, 2, 1, 2) == 360.0);
  CHECK(hw::plan_comedi_stream(fast_ai, stream(360, 2)).ok());
  CHECK_FALSE(hw::plan_comedi_stream(fast_ai, stream(340, 2)).ok());
}

TEST_CASE("comedi refuses oversampling, channels, dwell and lengths beyond the board", "[comedi]") {
  for (const int osr : {0, -1, (1 << 24) + 1}) {
    auto r = hw::plan_comedi_stream(ni_6251(), stream(1e7, osr));
    REQUIRE_FALSE(r.ok());
    CHECK(contains(r.error().message(), "1..16777216"));
  }
  auto ai = stream(2000, 1);
  ai.ai_channels = {16};
  auto r1 = hw::plan_comedi_stream(ni_6251(), ai);
  REQUIRE_FALSE(r1.ok());
  CHECK(contains(r1.error().message(), "no AI channel 16"));
  auto ao = stream(2000, 1);
  ao.ao_channels = {0, 2};
  CHECK(contains(hw::plan_comedi_stream(ni_6251(), ao).error().message(), "no AO channel 2"));
  auto none = stream(2000, 1);
  none.ai_channels.clear();
  CHECK_FALSE(hw::plan_comedi_stream(ni_6251(), none).ok());
  // Five AI channels: the board model has no timed AI period for five.
  auto five = stream(1e6, 1);
  five.ai_channels = {0, 1, 2, 3, 4};
  CHECK(contains(hw::plan_comedi_stream(ni_6251(), five).error().message(), "5 channel"));
  // Longer than the AO timer's 0.84 s.
  auto slow = hw::plan_comedi_stream(ni_6251(), stream(1e9, 1, 100));
  REQUIRE_FALSE(slow.ok());
  CHECK(contains(slow.error().message(), "longest period, 838860800 ns"));
  // 2^24 scans per command: 4096 x 4096 at 1x fits, at 2x it does not.
  CHECK(hw::plan_comedi_stream(ni_6251(), stream(1000, 1, 4096 * 4096)).ok());
  auto longer = hw::plan_comedi_stream(ni_6251(), stream(2000, 2, 4096 * 4096));
  REQUIRE_FALSE(longer.ok());
  CHECK(contains(longer.error().message(), "16777216 scans"));
  CHECK(contains(longer.error().message(), "ao_samples = 0"));
  CHECK(hw::plan_comedi_stream(ni_6251(), stream(2000, 2, 0)).ok());
  // A one-sample AO command never ends on NI.
  CHECK(
      contains(hw::plan_comedi_stream(ni_6251(), stream(1000, 1, 1)).error().message(), "park()"));
  CHECK_FALSE(hw::plan_comedi_stream(ni_6251(), stream(std::nan(""), 1)).ok());
  CHECK_FALSE(hw::plan_comedi_stream(ni_6251(), stream(-5, 1)).ok());
}

TEST_CASE("comedi period probing: 1 ns request, asked again until it stays, tick, longest",
          "[comedi]") {
  TimerModel ai{{0, 800, 2000}, 50};
  auto fn = ai.fn();
  CHECK(*hw::probe_comedi_min_period(fn, 1, "AI") == 800u);
  CHECK(*hw::probe_comedi_min_period(fn, 2, "AI") == 2000u);
  CHECK(*hw::probe_comedi_period(fn, 1, 1040, "AI") == 1050u);
  CHECK(*hw::probe_comedi_period_quantum(fn, 1, "AI") == 50u);
  TimerModel x{{0, 500}, 10};
  CHECK(*hw::probe_comedi_period_quantum(x.fn(), 1, "AI") == 10u);
  TimerModel us{{0, 1000}, 1000};
  CHECK(*hw::probe_comedi_period_quantum(us.fn(), 1, "AI") == 1000u);

  // The longest period: asked at 2^32 - 1 - min; the model clamps to 2^24 ticks.
  TimerModel ao{{0, 350, 500}, 50, 50u << 24};
  CHECK(*hw::probe_comedi_max_period(ao.fn(), 2, "AO") == (50u << 24));

  // A driver whose proposal moves when the rounded period is asked again (its convert_arg is
  // computed from the request): the probe follows it until it stays put.
  int n = 0;
  hw::ComediGenericTimed drifting = [&n](unsigned, unsigned p) -> std::optional<ComediCmd> {
    ++n;
    ComediCmd c;
    c.scan_begin_src = cc::trig_timer;
    c.scan_begin_arg = p < 800 ? 800 : (p == 800 ? 850 : p);
    return c;
  };
  CHECK(*hw::probe_comedi_min_period(drifting, 1, "AI") == 850u);
  CHECK(n == 3);

  // Scans made of timed conversions (scan_begin TRIG_FOLLOW): the period is convert x nchan.
  hw::ComediGenericTimed follow = [](unsigned, unsigned p) -> std::optional<ComediCmd> {
    ComediCmd c;
    c.scan_begin_src = cc::trig_follow;
    c.convert_src = cc::trig_timer;
    c.convert_arg = 1000;
    return c;
  };
  CHECK(*hw::probe_comedi_period(follow, 3, 3000, "AI") == 3000u);
  auto untimed = hw::probe_comedi_min_period(
      [](unsigned, unsigned) -> std::optional<ComediCmd> { return std::nullopt; }, 1, "AO x");
  REQUIRE_FALSE(untimed.ok());
  CHECK(contains(untimed.error().message(), "AO x: no timed command with 1 channel"));
}

TEST_CASE("comedi buffer planning: preload the AO buffer, half-buffer chunks, 64 MiB cap",
          "[comedi]") {
  auto b = ni_6251();  // AO 64 KiB of 16-bit samples, AI 1 MiB of 32-bit samples
  auto p = hw::plan_comedi_buffers(b, 2, 1);
  REQUIRE(p.ok());
  CHECK(p->preload_ao_values == 32768u);
  CHECK(p->write_chunk_values == 16384u);
  CHECK(p->read_chunk_values == 131072u);
  // Whole scans only: three AI channels from 512 KiB of 4-byte samples.
  auto p3 = hw::plan_comedi_buffers(b, 2, 3);
  CHECK(p3->read_chunk_values == 131070u);
  CHECK(p3->read_chunk_values % 3 == 0u);
  // A huge AI buffer still reads at most 64 MiB at a time.
  b.ai.buffer_bytes = std::size_t{512} << 20;
  CHECK(hw::plan_comedi_buffers(b, 2, 1)->read_chunk_values == (std::size_t{64} << 20) / 4);
  // No buffer: refused with the sizes named.
  b.ao.buffer_bytes = 2;
  auto tiny = hw::plan_comedi_buffers(b, 2, 1);
  REQUIRE_FALSE(tiny.ok());
  CHECK(contains(tiny.error().message(), "AO buffer (2 bytes)"));
  // The command cap: the device's stop count, or 64 MiB of samples if less.
  CHECK(hw::comedi_command_scan_cap(std::size_t{1} << 24, 4) == (std::size_t{1} << 24));
  CHECK(hw::comedi_command_scan_cap(std::size_t{1} << 24, 8) == (std::size_t{1} << 23));
  CHECK(hw::comedi_command_scan_cap(1000, 2) == 1000u);
}

TEST_CASE("comedi raw <-> volts round trip at the range ends, 16-bit and 32-bit samples",
          "[comedi]") {
  const hw::ComediConverter c16({-10, 10}, 65535);
  CHECK(c16.from_volts(-10) == 0u);
  CHECK(c16.from_volts(10) == 65535u);
  CHECK(c16.to_volts(0) == -10.0);
  CHECK(c16.to_volts(65535) == 10.0);
  CHECK(c16.from_volts(0) == 32768u);  // 32767.5 rounds up
  CHECK(c16.to_volts(32768) == Approx(20.0 / 65535 * 0.5).margin(1e-12));
  CHECK(c16.from_volts(12) == 65535u);  // clamped, never wraps
  CHECK(c16.from_volts(-12) == 0u);
  CHECK(c16.from_volts(std::nan("")) == 0u);
  for (std::uint32_t code : {0u, 1u, 12345u, 65534u, 65535u})
    CHECK(c16.from_volts(c16.to_volts(code)) == code);

  // An 18-bit converter in 32-bit samples: codes above 16 bits survive the container.
  const hw::ComediConverter c18({-5, 5}, 262143);
  const std::vector<hw::ComediConverter> one{c18};
  const std::vector<float> v = {-5.0f, 5.0f, 0.0f, 4.99f};
  std::vector<std::byte> raw(v.size() * 4);
  hw::encode_comedi_samples(v, one, 4, raw);
  std::uint32_t top = 0;
  std::memcpy(&top, raw.data() + 4, 4);
  CHECK(top == 262143u);
  std::vector<float> back(v.size());
  hw::decode_comedi_samples(raw, one, 4, back);
  for (std::size_t i = 0; i < v.size(); ++i) CHECK(back[i] == Approx(v[i]).margin(10.0 / 262143));

  // 16-bit samples, interleaved x/y with different ranges.
  const std::vector<hw::ComediConverter> xy{hw::ComediConverter({-10, 10}, 65535),
                                            hw::ComediConverter({-5, 5}, 65535)};
  const std::vector<float> pts = {10.0f, -5.0f, -10.0f, 5.0f};
  std::vector<std::byte> raw16(pts.size() * 2);
  hw::encode_comedi_samples(pts, xy, 2, raw16);
  std::uint16_t s[4];
  std::memcpy(s, raw16.data(), sizeof s);
  CHECK(s[0] == 65535);
  CHECK(s[1] == 0);
  CHECK(s[2] == 0);
  CHECK(s[3] == 65535);
  std::vector<float> back16(pts.size());
  hw::decode_comedi_samples(raw16, xy, 2, back16);
  CHECK(back16 == pts);
}

TEST_CASE("comedi softcal polynomials replace the linear conversion", "[comedi]") {
  hw::ComediPolynomial to;  // v = -10.02 + 3.0518e-4 (x - 0) + 1e-12 x^2
  to.coefficients[0] = -10.02;
  to.coefficients[1] = 3.0518e-4;
  to.coefficients[2] = 1e-12;
  to.order = 2;
  hw::ComediPolynomial from;  // code = 32768 + 3276.8 (v - 0.01)
  from.coefficients[0] = 32768;
  from.coefficients[1] = 3276.8;
  from.expansion_origin = 0.01;
  from.order = 1;
  hw::ComediConverter c({-10, 10}, 65535);
  CHECK_FALSE(c.calibrated());
  c.set_calibration(to, from);
  CHECK(c.calibrated());
  CHECK(c.to_volts(1000) == Approx(-10.02 + 0.30518 + 1e-6));
  CHECK(c.from_volts(0.01) == 32768u);
  CHECK(c.from_volts(1.01) == 36045u);  // 32768 + 3276.8 rounds to 36045
  // Only one direction calibrated: the other stays linear.
  hw::ComediConverter half({-10, 10}, 65535);
  half.set_calibration(to, std::nullopt);
  CHECK(half.from_volts(10) == 65535u);
}

TEST_CASE("comedi_test: AO disabled, AI started at once, whole-us periods", "[comedi]") {
  const ComediBoard b = comedi_test();
  auto plan = hw::plan_comedi_stream(b, stream(1500, 1, 1000));
  INFO(plan.error().message());
  REQUIRE(plan.ok());
  CHECK_FALSE(plan->ao_cmd.has_value());
  CHECK(plan->ai_cmd.start_src == cc::trig_now);
  CHECK(plan->ai_cmd.stop_arg == 1000u);
  CHECK(plan->config.ao_period_ns == 2000.0);  // 1.5 us -> 2 us
  CHECK(plan->buffers.preload_ao_values == 0u);
  // The AO minimum does not apply (no AO command) and a one-sample stream is fine.
  CHECK(hw::plan_comedi_stream(b, stream(1000, 1, 1)).ok());
  CHECK_FALSE(hw::plan_comedi_stream(b, stream(400, 1, 1)).ok());
}

TEST_CASE("comedi command changes are named field by field", "[comedi]") {
  ComediCmd a;
  a.scan_begin_arg = 1000;
  ComediCmd b = a;
  CHECK(hw::describe_comedi_cmd_change(a, b) == "nothing");
  b.scan_begin_arg = 1050;
  b.stop_arg = 7;
  CHECK(hw::describe_comedi_cmd_change(a, b) == "scan_begin_arg 1000 -> 1050, stop_arg 0 -> 7");
}

TEST_CASE("comedi timeout is 1.1 x expected + 0.1 s", "[comedi]") {
  CHECK(hw::comedi_timeout(1e9).count() == 1200);
  CHECK(hw::comedi_timeout(0).count() == 100);
  CHECK(hw::comedi_timeout(512.0 * 512 * 1000).count() == 389);  // 288.36 + 100, rounded up
}

TEST_CASE("comedi DAQ on a missing device fails at open naming the device and the cause",
          "[comedi]") {
  auto daq = hw::make_comedi_daq("/dev/comedi9");
  CHECK(daq->name() == "comedi /dev/comedi9");
  CHECK_FALSE(daq->is_open());
  const auto st = daq->open();
  REQUIRE(st);
  CHECK(st.code == core::Errc::not_found);
  CHECK(contains(st.message(), "comedi /dev/comedi9: cannot open"));
  CHECK(contains(st.message(), "No such file or directory"));
  CHECK(contains(st.message(), "comedi_config"));
  CHECK_FALSE(daq->is_open());
  CHECK(daq->capabilities().device == "comedi /dev/comedi9");

  // Everything else fails cleanly, naming the device, without waiting.
  auto prep = daq->prepare(DaqStreamConfig{});
  REQUIRE_FALSE(prep.ok());
  CHECK(prep.error().code == core::Errc::failed_precondition);
  CHECK(contains(prep.error().message(), "/dev/comedi9"));
  const std::vector<float> xy = {0.0f, 0.0f};
  std::vector<float> in(4);
  for (const auto& s : {daq->start(xy), daq->write_ao(xy, std::chrono::milliseconds(10)),
                        daq->read_ai(in, std::chrono::milliseconds(10)), daq->park(xy)}) {
    REQUIRE(s);
    CHECK(s.code == core::Errc::failed_precondition);
    CHECK(contains(s.message(), "comedi /dev/comedi9"));
    CHECK(contains(s.message(), "not open"));
  }
  daq->stop();
  daq->close();
}
