// hw::ComediDaq's device code against the comedilib stand-in (fake_comedilib.hpp): what it reads
// at open(), the command protocol, the trigger order, streaming through the comedi file with
// the AO -> AI loopback as ground truth, timeouts, stream end, stop, park and comedi_test. No
// kernel driver is involved.
#include <catch2/catch.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <thread>

#include "fake_comedilib.hpp"
#include "semservo/hw/comedi_daq.hpp"

using namespace semservo;
using namespace std::chrono_literals;
using hw::DaqStreamConfig;
using test::fake_comedi;
using test::reset_fake_comedi;

namespace {

struct Opened {
  std::unique_ptr<hw::ComediDaq> daq;
  explicit Opened(void (*configure)() = nullptr) {
    reset_fake_comedi();
    if (configure) configure();
    daq = std::make_unique<hw::ComediDaq>(fake_comedi().path);
    const auto st = daq->open();
    INFO(st.message());
    REQUIRE_FALSE(st);
  }
};

DaqStreamConfig xy_stream(std::size_t n, int osr, double dwell_ns) {
  DaqStreamConfig c;
  c.ao_channels = {0, 1};
  c.ai_channels = {0, 1};  // wired back from AO0, AO1
  c.ao_range = {-5, 5};
  c.ai_range = {-10, 10};
  c.ao_period_ns = dwell_ns;
  c.ai_per_ao = osr;
  c.ao_samples = n;
  return c;
}

// x: a ramp over [-4, 4] V, y: a slower ramp (interleaved x, y).
std::vector<float> ramp(std::size_t n, std::size_t from = 0) {
  std::vector<float> v;
  for (std::size_t k = from; k < from + n; ++k) {
    v.push_back(static_cast<float>(-4.0 + 8.0 * static_cast<double>(k % 1000) / 999.0));
    v.push_back(static_cast<float>(-2.0 + 0.001 * static_cast<double>(k % 4000)));
  }
  return v;
}

// One AO LSB of +-5 V plus one AI LSB of +-10 V at 16 bits.
constexpr double kLoopbackTol = 10.0 / 65535 + 20.0 / 65535;

void check_loopback(const std::vector<float>& ao, const std::vector<float>& ai, int osr) {
  REQUIRE(ai.size() == ao.size() * static_cast<std::size_t>(osr));
  std::size_t bad = 0;
  for (std::size_t s = 0; s < ao.size() / 2; ++s)
    for (int i = 0; i < osr; ++i)
      for (std::size_t c = 0; c < 2; ++c)
        if (std::abs(ai[(s * osr + i) * 2 + c] - ao[s * 2 + c]) > kLoopbackTol) ++bad;
  CHECK(bad == 0u);
}

bool has(const std::vector<std::string>& log, const std::string& e) {
  return std::find(log.begin(), log.end(), e) != log.end();
}

}  // namespace

TEST_CASE("comedi device: open reads the board and probes its timing", "[comedi]") {
  Opened o;
  const hw::ComediBoard& b = o.daq->board();
  CHECK(b.driver == "ni_pcimio");
  CHECK(b.board_name == "pci-6251");
  CHECK(b.ai.index == 0);
  CHECK(b.ao.index == 1);
  CHECK(b.ai.n_channels == 16);
  CHECK(b.ai.sample_bytes() == 4u);
  CHECK(b.ao.sample_bytes() == 2u);
  REQUIRE(b.ai.ranges.size() == 3);
  CHECK(std::isnan(b.ai.ranges[2].min_v));  // the mA range is not a voltage range
  CHECK(b.min_ai_period_ns[1] == 800.0);
  CHECK(b.min_ai_period_ns[2] == 2000.0);
  CHECK(b.min_ai_period_ns[16] == 16000.0);
  CHECK(b.min_ao_period_ns[1] == 350.0);
  CHECK(b.min_ao_period_ns[2] == 500.0);
  CHECK(b.period_quantum_ns == 50.0);
  CHECK(b.max_ao_period_ns == double(50u << 24));
  CHECK(b.max_command_scans == (std::size_t{1} << 24));
  const auto caps = o.daq->capabilities();
  CHECK(caps.device == "comedi ni_pcimio (pci-6251) on /dev/comedi-fake");
  CHECK(caps.ai_ranges.size() == 2);
  CHECK(caps.min_ao_period_ns == 500.0);
  CHECK(caps.min_ai_period_ns == 800.0);
  CHECK(caps.buffer_samples == 8192u);
}

TEST_CASE("comedi device: a stream loops AO back into AI, triggered AO then AI", "[comedi]") {
  Opened o;
  // 6000 x/y samples: 12000 values, more than the 8192 the AO buffer preloads.
  auto cfg = o.daq->prepare(xy_stream(6000, 1, 2030));
  INFO(cfg.error().message());
  REQUIRE(cfg.ok());
  CHECK(cfg->ao_period_ns == 2050.0);  // 2030 ns rounded to the 50 ns tick
  CHECK(cfg->ao_range.max_v == 5.0);
  // command_test chose the conversion time (0 -> 200 ns); the rest stayed as planned.
  CHECK(o.daq->plan()->ai_cmd.convert_arg == 200u);
  const auto ao = ramp(6000);
  REQUIRE_FALSE(o.daq->start(ao));
  std::vector<float> ai(ao.size());
  const auto st = o.daq->read_ai(ai, 2s);
  INFO(st.message());
  REQUIRE_FALSE(st);
  check_loopback(ao, ai, 1);
  o.daq->stop();
  const auto log = fake_comedi().events();
  REQUIRE(log.size() >= 4);
  CHECK(std::vector<std::string>(log.begin(), log.begin() + 4) ==
        std::vector<std::string>{"command ai", "command ao", "trigger ao 18", "trigger ai 0"});
  CHECK(has(log, "cancel ai"));
  CHECK(has(log, "cancel ao"));
}

TEST_CASE("comedi device: oversampled stream read in pieces, then the end is reported",
          "[comedi]") {
  Opened o;
  REQUIRE(o.daq->prepare(xy_stream(500, 4, 8000)).ok());
  const auto ao = ramp(500);
  REQUIRE_FALSE(o.daq->start(ao));
  std::vector<float> ai(ao.size() * 4);
  const std::size_t half = ai.size() / 2;
  REQUIRE_FALSE(o.daq->read_ai(std::span<float>(ai).first(half), 2s));
  REQUIRE_FALSE(o.daq->read_ai(std::span<float>(ai).subspan(half), 2s));
  check_loopback(ao, ai, 4);
  // The finite command is over: asking for more ends with a clear error, at once.
  std::vector<float> more(2);
  const auto t0 = std::chrono::steady_clock::now();
  const auto st = o.daq->read_ai(more, 2s);
  REQUIRE(st);
  CHECK(st.message().find("stream ended after 0 of 8 bytes") != std::string::npos);
  CHECK(std::chrono::steady_clock::now() - t0 < 1s);
  o.daq->stop();
}

TEST_CASE("comedi device: open-ended stream with a writer and a reader thread", "[comedi]") {
  Opened o;
  REQUIRE(o.daq->prepare(xy_stream(0, 2, 4000)).ok());
  constexpr std::size_t kChunk = 1000, kChunks = 40;
  const auto all = ramp(kChunk * kChunks);
  REQUIRE_FALSE(o.daq->start(std::span<const float>(all).first(2 * kChunk)));
  core::Status writer_status;
  std::thread writer([&] {
    for (std::size_t c = 1; c < kChunks && !writer_status; ++c)
      writer_status =
          o.daq->write_ao(std::span<const float>(all).subspan(2 * kChunk * c, 2 * kChunk), 2s);
  });
  std::vector<float> ai(all.size() * 2);
  core::Status reader_status;
  for (std::size_t c = 0; c < kChunks && !reader_status; ++c)
    reader_status = o.daq->read_ai(std::span<float>(ai).subspan(4 * kChunk * c, 4 * kChunk), 2s);
  writer.join();
  INFO(writer_status.message() << " / " << reader_status.message());
  REQUIRE_FALSE(writer_status);
  REQUIRE_FALSE(reader_status);
  check_loopback(all, ai, 2);
  o.daq->stop();
  // After stop() a new stream starts clean.
  REQUIRE(o.daq->prepare(xy_stream(100, 1, 2000)).ok());
  const auto again = ramp(100, 500);
  REQUIRE_FALSE(o.daq->start(again));
  std::vector<float> back(again.size());
  REQUIRE_FALSE(o.daq->read_ai(back, 2s));
  check_loopback(again, back, 1);
}

TEST_CASE("comedi device: a stuck board times out, never hangs", "[comedi]") {
  Opened o([] { fake_comedi().stuck = true; });
  REQUIRE(o.daq->prepare(xy_stream(100, 1, 2000)).ok());
  REQUIRE_FALSE(o.daq->start(ramp(100)));
  std::vector<float> ai(200);
  const auto t0 = std::chrono::steady_clock::now();
  const auto st = o.daq->read_ai(ai, 200ms);
  const auto waited = std::chrono::steady_clock::now() - t0;
  REQUIRE(st);
  CHECK(st.code == core::Errc::timeout);
  CHECK(st.message().find("comedi ni_pcimio (pci-6251) on /dev/comedi-fake: AI read timed out") !=
        std::string::npos);
  CHECK(waited >= 190ms);
  CHECK(waited < 1s);
  o.daq->stop();
}

TEST_CASE("comedi device: AO trigger falls back to 0 on kernels that refuse 18", "[comedi]") {
  Opened o([] { fake_comedi().ao_trignums = {0}; });
  REQUIRE(o.daq->prepare(xy_stream(100, 1, 2000)).ok());
  const auto ao = ramp(100);
  REQUIRE_FALSE(o.daq->start(ao));
  std::vector<float> ai(ao.size());
  REQUIRE_FALSE(o.daq->read_ai(ai, 2s));
  check_loopback(ao, ai, 1);
  const auto log = fake_comedi().events();
  CHECK(has(log, "trigger ao 18 refused"));
  CHECK(has(log, "trigger ao 0"));
}

TEST_CASE("comedi device: a command the driver would change is refused with the field named",
          "[comedi]") {
  Opened o;
  fake_comedi().quantum_ns = 100;  // the driver now rounds to 100 ns, the probe said 50
  const auto r = o.daq->prepare(xy_stream(100, 1, 2050));
  REQUIRE_FALSE(r.ok());
  CHECK(r.error().message().find("command not accepted as planned") != std::string::npos);
  CHECK(r.error().message().find("scan_begin_arg 2050 -> 2100") != std::string::npos);
  CHECK(o.daq->plan() == nullptr);
}

TEST_CASE("comedi device: misuse is refused without touching the board", "[comedi]") {
  Opened o;
  std::vector<float> ai(2);
  CHECK(o.daq->start(ramp(10)).message().find("before prepare()") != std::string::npos);
  CHECK(o.daq->read_ai(ai, 10ms).message().find("no stream running") != std::string::npos);
  CHECK(o.daq->write_ao(ramp(1), 10ms).message().find("no stream running") != std::string::npos);
  REQUIRE(o.daq->prepare(xy_stream(100, 1, 2000)).ok());
  CHECK(o.daq->start({}).code == core::Errc::invalid_argument);  // nothing to preload
  const std::vector<float> odd = {0.0f, 0.0f, 0.0f};
  CHECK(o.daq->start(odd).code == core::Errc::invalid_argument);
  REQUIRE_FALSE(o.daq->start(ramp(100)));
  CHECK(o.daq->start(ramp(100)).code == core::Errc::busy);
  CHECK(o.daq->prepare(xy_stream(100, 1, 2000)).error().code == core::Errc::busy);
  CHECK(o.daq->write_ao(odd, 10ms).code == core::Errc::invalid_argument);
  std::vector<float> three(3);
  CHECK(o.daq->read_ai(three, 10ms).code == core::Errc::invalid_argument);
  o.daq->stop();
  o.daq->stop();  // always safe
  o.daq->close();
  CHECK_FALSE(o.daq->is_open());
  CHECK(o.daq->read_ai(ai, 10ms).code == core::Errc::failed_precondition);
}

TEST_CASE("comedi device: park writes the point with data_write on the stream's range",
          "[comedi]") {
  Opened o;
  // Before any stream: channels 0.., the tightest range covering +-10 V (range 0).
  const std::vector<float> centre = {0.0f, 0.0f};
  REQUIRE_FALSE(o.daq->park(centre));
  REQUIRE(o.daq->prepare(xy_stream(100, 1, 2000)).ok());  // AO on +-5 V (range 1)
  const std::vector<float> p = {1.0f, -2.0f};
  REQUIRE_FALSE(o.daq->park(p));
  const auto log = fake_comedi().events();
  CHECK(has(log, "data_write 1 0 0 0 32768"));
  CHECK(has(log, "data_write 1 1 0 0 32768"));
  CHECK(has(log, "data_write 1 0 1 0 39321"));  // (1 + 5) / 10 x 65535
  CHECK(has(log, "data_write 1 1 1 0 19661"));  // (-2 + 5) / 10 x 65535 = 19660.5
  const std::vector<float> outside = {6.0f, 0.0f};
  const auto st = o.daq->park(outside);
  REQUIRE(st);
  CHECK(st.message().find("park ao0 at 6 V outside [-5, 5] V") != std::string::npos);
  CHECK(o.daq->park(std::vector<float>{1.0f}).code == core::Errc::invalid_argument);
}

TEST_CASE("comedi device: comedi_test streams AI at once and drops AO", "[comedi]") {
  Opened o([] {
    fake_comedi().driver = "comedi_test";
    fake_comedi().board = "comedi_test";
    fake_comedi().quantum_ns = 1000;
  });
  auto cfg = xy_stream(300, 1, 1500);
  cfg.ai_channels = {0};
  auto r = o.daq->prepare(cfg);
  INFO(r.error().message());
  REQUIRE(r.ok());
  CHECK_FALSE(o.daq->plan()->ao_cmd.has_value());
  CHECK(o.daq->capabilities().ao_channels == 0);
  REQUIRE_FALSE(o.daq->start({}));
  REQUIRE_FALSE(o.daq->write_ao(ramp(10), 10ms));  // accepted, never reaches AI
  std::vector<float> ai(300);
  REQUIRE_FALSE(o.daq->read_ai(ai, 2s));
  for (std::size_t k = 0; k < ai.size(); ++k)
    CHECK(ai[k] == Approx(std::fmod(k * 0.001, 1.0)).margin(20.0 / 65535));
  const auto log = fake_comedi().events();
  CHECK(log.front() == "command ai");
  CHECK_FALSE(has(log, "command ao"));
  CHECK_FALSE(has(log, "trigger ai 0"));
  o.daq->stop();
}

TEST_CASE("comedi device: open errors name the device and what to do", "[comedi]") {
  reset_fake_comedi();
  hw::ComediDaq denied(fake_comedi().denied_path);
  const auto st = denied.open();
  REQUIRE(st);
  CHECK(st.code == core::Errc::permission_denied);
  CHECK(st.message().find("comedi /dev/comedi-denied: cannot open: Permission denied") !=
        std::string::npos);
  CHECK(st.message().find("udev rule") != std::string::npos);
  hw::ComediDaq missing("/dev/comedi7");
  CHECK(missing.open().code == core::Errc::not_found);
}
