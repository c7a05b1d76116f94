// The NV 40/3 driver against the fake amplifier over a real pseudo-terminal pair.
#include <catch2/catch.hpp>

#include <chrono>
#include <random>
#include <sstream>

#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/stub_serial_line.hpp"

using namespace semservo;
using namespace std::chrono_literals;

namespace {

struct Rig {
  std::shared_ptr<hw::InMemoryPiezoPlant> plant = std::make_shared<hw::InMemoryPiezoPlant>();
  std::unique_ptr<hw::FakeNv40> fake;
  std::unique_ptr<hw::Nv40SerialStage> stage;

  explicit Rig(hw::Nv40Config cfg = {}, hw::FakeNv40::Options opt = {}) {
    fake = std::make_unique<hw::FakeNv40>(plant, opt);
    REQUIRE_FALSE(fake->start());
    stage =
        std::make_unique<hw::Nv40SerialStage>(hw::make_asio_serial_line(fake->device_path()), cfg);
  }
  void up() {
    auto st = stage->connect();
    INFO(st.message());
    REQUIRE_FALSE(st);
    st = stage->enable();
    INFO(st.message());
    REQUIRE_FALSE(st);
  }
};

double elapsed_ms(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

/// Parses "set,<ch>,<v>" lines; false for other commands.
bool parse_set(const std::string& cmd, int& ch, double& v) {
  if (cmd.rfind("set,", 0) != 0) return false;
  std::istringstream in(cmd.substr(4));
  char comma = 0;
  in >> ch >> comma >> v;
  return static_cast<bool>(in) && comma == ',';
}

}  // namespace

TEST_CASE("NV40 driver: connect, enable, set and read back over a PTY", "[unit][devices]") {
  Rig rig;
  CHECK(rig.stage->state() == hw::DeviceState::disconnected);
  rig.up();
  CHECK(rig.fake->remote(0));
  CHECK(rig.fake->remote(2));
  auto v = rig.stage->set_voltage_v(0, 7.25);
  REQUIRE(v.ok());
  CHECK(*v == Approx(7.25));
  CHECK(rig.plant->voltage_v(0) == Approx(7.25));
  auto back = rig.stage->voltage_v(0);
  REQUIRE(back.ok());
  CHECK(*back == Approx(7.25));
  REQUIRE(rig.stage->set_voltage_v(1, -3.5).ok());
  auto all = rig.stage->measure_v();
  REQUIRE(all.ok());
  CHECK((*all)[0] == Approx(7.25));
  CHECK((*all)[1] == Approx(-3.5));
  CHECK((*all)[2] == Approx(0.0));
  auto um = rig.stage->position_um(0);
  REQUIRE(um.ok());
  CHECK(*um == Approx((7.25 + 20.0) * 100.0 / 150.0));
}

TEST_CASE("NV40 driver: motion only while enabled", "[unit][devices]") {
  Rig rig;
  auto r = rig.stage->set_voltage_v(0, 5.0);
  REQUIRE_FALSE(r.ok());
  CHECK(r.error().code == core::make_error_code(core::Errc::failed_precondition));
  REQUIRE_FALSE(rig.stage->connect());
  r = rig.stage->set_voltage_v(0, 5.0);
  REQUIRE_FALSE(r.ok());
  CHECK_THAT(r.error().message(), Catch::Contains("not enabled"));
  CHECK(rig.fake->requests().size() == 1);  // only the ERR? handshake was sent
  REQUIRE_FALSE(rig.stage->enable());
  REQUIRE(rig.stage->set_voltage_v(0, 5.0).ok());
  REQUIRE_FALSE(rig.stage->disable());
  CHECK_FALSE(rig.stage->set_voltage_v(0, 6.0).ok());
  CHECK(rig.plant->voltage_v(0) == Approx(5.0));
  rig.stage->disconnect();
  CHECK(rig.stage->state() == hw::DeviceState::disconnected);
}

TEST_CASE("NV40 driver: clamps to the voltage range and splits large steps", "[unit][devices]") {
  hw::Nv40Config cfg;
  cfg.limits[0] = {-20.0, 130.0, 10.0};
  Rig rig(cfg);
  rig.up();
  auto v = rig.stage->set_voltage_v(0, 500.0);
  REQUIRE(v.ok());
  CHECK(*v == Approx(130.0));
  CHECK(rig.plant->voltage_v(0) == Approx(130.0));
  v = rig.stage->set_voltage_v(0, -1e6);
  REQUIRE(v.ok());
  CHECK(*v == Approx(-20.0));
  double prev = 0.0;
  int sets = 0;
  for (const auto& [axis, volts] : rig.plant->history()) {
    if (axis != 0) continue;
    CHECK(volts >= -20.0);
    CHECK(volts <= 130.0);
    CHECK(std::abs(volts - prev) <= 10.0 + 1e-9);
    prev = volts;
    ++sets;
  }
  CHECK(sets == 13 + 15);  // 0 -> 130 in 10 V steps, then 130 -> -20
  auto bad = rig.stage->set_voltage_v(0, std::nan(""));
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.error().code == core::make_error_code(core::Errc::invalid_argument));
}

TEST_CASE(
    "NV40 driver: installation limits wider than the amplifier are cut to its range, and "
    "micrometres keep "
    "their origin",
    "[unit][devices]") {
  hw::Nv40Config cfg;
  cfg.limits[0] = {-50.0, 200.0, 10.0};  // wider than the NV 40/3's -20..130 V on both ends
  cfg.limits[1] = {10.0, 70.0, 10.0};    // narrower: 20..60 um
  Rig rig(cfg);
  CHECK(rig.stage->limits_v(0).min_v == -20.0);
  CHECK(rig.stage->limits_v(0).max_v == 130.0);
  CHECK(rig.stage->hardware_limits_v(1).min_v == -20.0);
  CHECK(rig.stage->limits_um(1).min_um == Approx(20.0));
  CHECK(rig.stage->limits_um(1).max_um == Approx(60.0));
  rig.plant->set_voltage_v(1, 10.0);  // enable refuses an output outside the limits
  rig.up();
  auto v = rig.stage->set_voltage_v(0, -45.0);
  REQUIRE(v.ok());
  CHECK(*v == Approx(-20.0));
  // Open-loop micrometres count from the amplifier's -20 V, not from the installation's 10 V.
  auto um = rig.stage->move_to_um(1, 40.0);
  REQUIRE(um.ok());
  CHECK(*um == Approx(40.0));
  CHECK(rig.plant->voltage_v(1) == Approx(40.0));
  um = rig.stage->move_to_um(1, 0.0);  // below the installation's 20 um: clamped, and said so
  REQUIRE(um.ok());
  CHECK(*um == Approx(20.0));
  CHECK(rig.plant->voltage_v(1) == Approx(10.0));
}

TEST_CASE("NV40 driver: property: no command ever leaves the limits", "[unit][devices]") {
  hw::Nv40Config cfg;
  cfg.limits[0] = {-5.0, 95.5, 7.5};
  cfg.limits[1] = {0.0, 60.0, 2.0};
  cfg.limits[2] = {-20.0, 130.0, 25.0};
  cfg.check_errors_after_set = false;  // faster; the fake still latches any range error
  Rig rig(cfg);
  rig.up();
  std::vector<std::string> sent;
  rig.stage->on_command = [&](const std::string& c) { sent.push_back(c); };
  std::mt19937 rng(12345);
  std::uniform_real_distribution<double> wild(-400.0, 400.0);
  std::uniform_int_distribution<int> pick_axis(0, 2), pick_kind(0, 4);
  for (int i = 0; i < 400; ++i) {
    const int axis = pick_axis(rng);
    switch (pick_kind(rng)) {
      case 0:
        (void)rig.stage->set_voltage_v(axis, wild(rng));
        break;
      case 1:
        (void)rig.stage->set_voltage_v(axis, wild(rng) * 1e-3);
        break;
      case 2:
        (void)rig.stage->move_to_um(axis, wild(rng));
        break;
      case 3:
        (void)rig.stage->set_voltage_v(axis, std::numeric_limits<double>::infinity());
        break;
      default:
        (void)rig.stage->set_voltage_v(axis, cfg.limits[axis].max_v + 1e-7);
        break;
    }
  }
  std::array<double, 3> prev{0, 0, 0};
  int sets = 0;
  for (const auto& c : sent) {
    int ch = -1;
    double v = 0;
    if (!parse_set(c, ch, v)) continue;
    ++sets;
    REQUIRE(ch >= 0);
    REQUIRE(ch <= 2);
    const auto& lim = cfg.limits[static_cast<std::size_t>(ch)];
    INFO(c);
    REQUIRE(v >= lim.min_v);
    REQUIRE(v <= lim.max_v);
    REQUIRE(std::abs(v - prev[ch]) <= lim.max_step_v + 1e-9);
    prev[ch] = v;
  }
  CHECK(sets > 400);
  // What the amplifier received agrees with what was sent, and it never latched an error.
  for (const auto& [axis, volts] : rig.plant->history()) {
    CHECK(volts >= cfg.limits[axis].min_v);
    CHECK(volts <= cfg.limits[axis].max_v);
  }
  rig.stage->on_command = nullptr;
  REQUIRE_FALSE(rig.stage->disable());
}

TEST_CASE("NV40 driver: a silent device gives a timeout error within the timeout",
          "[unit][devices]") {
  hw::Nv40Config cfg;
  cfg.reply_timeout = 150ms;
  cfg.read_retries = 0;
  Rig rig(cfg);
  rig.up();
  rig.fake->set_silent(true);
  auto t0 = std::chrono::steady_clock::now();
  auto v = rig.stage->voltage_v(0);
  const double ms = elapsed_ms(t0);
  REQUIRE_FALSE(v.ok());
  CHECK(v.error().code == core::make_error_code(core::Errc::timeout));
  CHECK_THAT(v.error().message(), Catch::Contains("NV40/3 on " + rig.fake->device_path()) &&
                                      Catch::Contains("no reply to 'rk,0' within 150 ms"));
  CHECK(ms >= 140.0);
  CHECK(ms < 150.0 + 100.0);

  SECTION("retries are bounded by attempts x timeout") {
    hw::Nv40Config cfg2 = cfg;
    cfg2.read_retries = 2;
    Rig rig2(cfg2);
    rig2.up();
    rig2.fake->set_silent(true);
    t0 = std::chrono::steady_clock::now();
    auto r = rig2.stage->measure_v();
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("(3 attempts)"));
    CHECK(elapsed_ms(t0) < 3 * 150.0 + 150.0);
  }
  SECTION("a set is not retried: the ERR? check times out and the move reports it") {
    t0 = std::chrono::steady_clock::now();
    auto s = rig.stage->set_voltage_v(0, 1.0);
    REQUIRE_FALSE(s.ok());
    CHECK_THAT(s.error().message(), Catch::Contains("'ERR?'"));
    CHECK(elapsed_ms(t0) < 250.0);
    const auto reqs = rig.fake->requests();
    CHECK(std::count(reqs.begin(), reqs.end(), "set,0,1.000") == 1);
  }
}

TEST_CASE("NV40 driver: garbage replies give a parse error naming the line", "[unit][devices]") {
  Rig rig;
  rig.up();
  rig.fake->set_garbage(true);
  auto v = rig.stage->voltage_v(1);
  REQUIRE_FALSE(v.ok());
  CHECK(v.error().code == core::make_error_code(core::Errc::protocol_error));
  CHECK_THAT(v.error().message(), Catch::Contains(rig.fake->device_path()) &&
                                      Catch::Contains("cannot parse reply '#\\x7f?@!garbled'") &&
                                      Catch::Contains("'rk,1'"));
  auto m = rig.stage->measure_v();
  REQUIRE_FALSE(m.ok());
  CHECK_THAT(m.error().message(), Catch::Contains("expected 'aw,<x>,<y>,<z>'"));
}

TEST_CASE("NV40 driver: a hung-up line (PTY closed) gives a clear error quickly",
          "[unit][devices]") {
  Rig rig;
  rig.up();
  REQUIRE(rig.stage->set_voltage_v(0, 2.0).ok());
  rig.fake->hang_up();
  auto t0 = std::chrono::steady_clock::now();
  auto v = rig.stage->set_voltage_v(0, 3.0);
  REQUIRE_FALSE(v.ok());
  CHECK(v.error().code == core::make_error_code(core::Errc::unavailable));
  CHECK_THAT(v.error().message(), Catch::Contains("hung up"));
  auto r = rig.stage->voltage_v(0);
  REQUIRE_FALSE(r.ok());
  CHECK_THAT(r.error().message(), Catch::Contains("hung up"));
  CHECK(elapsed_ms(t0) < 3 * 200.0);
}

TEST_CASE("NV40 driver: device errors latched for ERR? come back as values", "[unit][devices]") {
  hw::Nv40Config cfg;
  cfg.limits[0] = {-20.0, 130.0, 100.0};
  hw::FakeNv40::Options opt;
  opt.min_v = -10.0;  // an amplifier whose range is narrower than the driver believes
  Rig rig(cfg, opt);
  rig.up();
  auto v = rig.stage->set_voltage_v(0, -15.0);
  REQUIRE_FALSE(v.ok());
  CHECK_THAT(v.error().message(), Catch::Contains("Parameter error in command: set,0,-15.000"));
  // Closed loop on an NV 40/3 without sensors is refused by the amplifier.
  auto st = rig.stage->set_closed_loop(1, true);
  REQUIRE(st);
  CHECK_THAT(st.message(), Catch::Contains("Closed loop not available"));
}

TEST_CASE("NV40 driver: closed loop commands micrometres", "[unit][devices]") {
  hw::FakeNv40::Options opt;
  opt.closed_loop_capable = true;
  opt.prompt = true;  // also exercises the "NV403CL>" prompt stripping
  Rig rig({}, opt);
  rig.up();
  REQUIRE_FALSE(rig.stage->set_closed_loop(0, true));
  CHECK(rig.fake->closed_loop(0));
  auto um = rig.stage->move_to_um(0, 12.5);
  REQUIRE(um.ok());
  CHECK(*um == Approx(12.5));
  CHECK(*rig.plant->position_um(0) == Approx(12.5).margin(1e-3));
  auto pos = rig.stage->position_um(0);
  REQUIRE(pos.ok());
  CHECK(*pos == Approx(12.5).margin(1e-3));
  CHECK_FALSE(rig.stage->set_voltage_v(0, 1.0).ok());
}

TEST_CASE("NV40 driver: scripted stub line", "[unit][devices]") {
  auto line = std::make_unique<hw::StubSerialLine>();
  auto* stub = line.get();
  stub->responder = [](const std::string& req) -> std::optional<std::string> {
    if (req == "ERR?") return std::string("ERROR,\"OK. No error.\"");
    if (req.rfind("rk,", 0) == 0) return req + ",abc";  // a malformed number
    return std::nullopt;
  };
  hw::Nv40SerialStage stage(std::move(line));
  REQUIRE_FALSE(stage.connect());
  auto st = stage.enable();
  REQUIRE(st);
  CHECK_THAT(st.message(), Catch::Contains("cannot parse reply 'rk,0,abc' to 'rk,0'"));
  CHECK(stub->requests.front() == "ERR?");
}
