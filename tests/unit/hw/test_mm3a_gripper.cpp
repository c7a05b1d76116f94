// The MM3A driver against its PTY fake, and the FT-G32 gripper against the fake DAQ.
#include <catch2/catch.hpp>

#include <chrono>

#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/fake_mm3a.hpp"
#include "semservo/hw/ftg32_daq_gripper.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nidaqmx_daq.hpp"
#include "semservo/hw/stub_serial_line.hpp"

using namespace semservo;
using namespace std::chrono_literals;

namespace {
struct Mm3aRig {
  std::shared_ptr<hw::InMemoryManipulatorPlant> plant =
      std::make_shared<hw::InMemoryManipulatorPlant>();
  hw::FakeMm3a fake{plant};
  std::unique_ptr<hw::Mm3aSerialManipulator> arm;
  explicit Mm3aRig(hw::Mm3aConfig cfg = {}) {
    REQUIRE_FALSE(fake.start());
    arm = std::make_unique<hw::Mm3aSerialManipulator>(
        hw::make_asio_serial_line(fake.device_path(), hw::mm3a_serial_config()), cfg);
  }
};
}  // namespace

TEST_CASE("MM3A driver: steps, counters and the life cycle over a PTY", "[unit][devices]") {
  hw::Mm3aConfig cfg;
  cfg.max_steps_per_command = 1000;
  Mm3aRig rig(cfg);
  CHECK_FALSE(rig.arm->move_steps(0, 10).ok());
  REQUIRE_FALSE(rig.arm->connect());
  auto refused = rig.arm->move_steps(0, 10);
  REQUIRE_FALSE(refused.ok());
  CHECK_THAT(refused.error().message(), Catch::Contains("not enabled"));
  REQUIRE_FALSE(rig.arm->enable());
  auto n = rig.arm->move_steps(0, 250);
  REQUIRE(n.ok());
  CHECK(*n == 250);
  n = rig.arm->move_steps(2, -40);
  REQUIRE(n.ok());
  n = rig.arm->move_steps(1, 99999);  // clamped to the per-command maximum
  REQUIRE(n.ok());
  CHECK(*n == 1000);
  CHECK(rig.plant->position_steps(0) == 250);
  CHECK(rig.plant->position_steps(1) == 1000);
  CHECK(rig.plant->position_steps(2) == -40);
  auto c = rig.arm->counters();
  REQUIRE(c.ok());
  CHECK(*c == std::array<long, 3>{250, 1000, -40});
  const auto reqs = rig.fake.requests();
  CHECK(std::find(reqs.begin(), reqs.end(), "coarse A +250") != reqs.end());
  CHECK(std::find(reqs.begin(), reqs.end(), "coarse C -40") != reqs.end());
  REQUIRE_FALSE(rig.arm->reset_counters());
  CHECK(*rig.arm->counters() == std::array<long, 3>{0, 0, 0});
  REQUIRE_FALSE(rig.arm->set_amplitude(1, 60));
  CHECK(rig.arm->set_amplitude(1, 81));
  REQUIRE_FALSE(rig.arm->disable());
  CHECK_FALSE(rig.arm->move_steps(0, 1).ok());
}

TEST_CASE("MM3A driver: a stalled axis, silence, garbage and hang-up are errors",
          "[unit][devices]") {
  hw::Mm3aConfig cfg;
  cfg.reply_timeout = 120ms;
  cfg.read_retries = 0;
  Mm3aRig rig(cfg);
  REQUIRE_FALSE(rig.arm->connect());
  REQUIRE_FALSE(rig.arm->enable());
  SECTION("stalled") {
    rig.fake.set_stalled(true);
    auto r = rig.arm->move_steps(1, 30);
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("counter B moved by +0 steps"));
  }
  SECTION("silent") {
    rig.fake.set_silent(true);
    const auto t0 = std::chrono::steady_clock::now();
    auto r = rig.arm->counters();
    REQUIRE_FALSE(r.ok());
    CHECK(r.error().code == core::make_error_code(core::Errc::timeout));
    CHECK_THAT(r.error().message(), Catch::Contains("MM3A on " + rig.fake.device_path() +
                                                    ": no reply to 'counterread;' within 120 ms"));
    CHECK(std::chrono::steady_clock::now() - t0 < 250ms);
  }
  SECTION("garbage") {
    rig.fake.set_garbage(true);
    auto r = rig.arm->counters();
    REQUIRE_FALSE(r.ok());
    CHECK(r.error().code == core::make_error_code(core::Errc::protocol_error));
    CHECK_THAT(r.error().message(), Catch::Contains("cannot parse reply '#\\x7f?@!garbled'"));
  }
  SECTION("hang-up") {
    rig.fake.hang_up();
    auto r = rig.arm->move_steps(0, 5);
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("hung up"));
  }
}

TEST_CASE("FT-G32 gripper: opening, clamping and force through the fake DAQ", "[unit][devices]") {
  auto plant = std::make_shared<hw::InMemoryGripperPlant>();
  auto daq = std::make_shared<hw::FakeDaq>(plant);
  hw::FtG32DaqGripper gripper(daq);
  CHECK_FALSE(gripper.set_opening_um(10).ok());
  REQUIRE_FALSE(gripper.connect());
  REQUIRE_FALSE(gripper.enable());
  REQUIRE_FALSE(gripper.tare());
  auto w = gripper.set_opening_um(20.0);
  REQUIRE(w.ok());
  CHECK(*w == Approx(20.0));
  CHECK(plant->opening_um() == Approx(20.0).margin(0.05));  // 12-bit DAC quantisation
  w = gripper.set_opening_um(100.0);
  REQUIRE(w.ok());
  CHECK(*w == Approx(30.0));
  CHECK(plant->actuation_v() == Approx(0.0));  // normally open: no voltage
  CHECK(gripper.set_actuation_v(1000.0).ok());
  CHECK(plant->actuation_v() <= 150.0);
  CHECK(gripper.commanded_opening_um() == Approx(0.0));
  // Close on a 12 um object to 8 um commanded: 4 um squeeze at 2 uN/um = 8 uN.
  plant->set_object_width_um(12.0);
  REQUIRE(gripper.set_opening_um(8.0).ok());
  auto f = gripper.force_un();
  REQUIRE(f.ok());
  CHECK(*f == Approx(8.0).margin(0.3));  // 4.9 mV ADC step = 0.24 uN
  CHECK_FALSE(gripper.set_actuation_v(std::nan("")).ok());
  daq->set_unplugged(true);
  auto bad = gripper.force_sensor_v();
  REQUIRE_FALSE(bad.ok());
  CHECK_THAT(bad.error().message(), Catch::Contains("unplugged"));
}

TEST_CASE("NI-DAQmx seam reports that it is not built", "[unit][devices]") {
  auto daq = std::make_shared<hw::NiDaqmxDaq>("Dev1");
  hw::FtG32DaqGripper gripper(daq);
  auto st = gripper.connect();
  REQUIRE(st);
  CHECK(st.code == core::make_error_code(core::Errc::unimplemented));
  CHECK_THAT(st.message(), Catch::Contains("NI-DAQmx"));
}

// Found by fuzz_mm3a: a reply with a counter near LONG_MAX made the next move's bookkeeping
// overflow (undefined behaviour). Such a reply is a protocol error naming it, and nothing moves.
TEST_CASE("MM3A driver: a counter reply beyond the counter range is refused", "[unit][devices]") {
  auto line = std::make_unique<hw::StubSerialLine>();
  line->request_terminator = ';';
  line->reply_terminator = "\r\n";
  line->responder = [](const std::string& req) -> std::optional<std::string> {
    if (req == "version") return std::string("MM3A controller 1.0");
    if (req == "counterread") return std::string("A 9223372036854775807 B 0 C 0");
    return std::nullopt;
  };
  auto* stub = line.get();
  hw::Mm3aConfig cfg;
  cfg.reply_timeout = 100ms;
  cfg.read_retries = 0;
  hw::Mm3aSerialManipulator arm(std::move(line), cfg);
  REQUIRE_FALSE(arm.connect());
  auto st = arm.enable();  // enable reads the counters
  REQUIRE(st);
  CHECK(st.code == core::make_error_code(core::Errc::protocol_error));
  CHECK_THAT(st.message(), Catch::Contains("cannot parse reply 'A 9223372036854775807 B 0 C 0'"));
  CHECK_FALSE(arm.move_steps(0, 10).ok());  // not enabled: refused before anything is sent
  for (const auto& r : stub->requests) CHECK(r.rfind("coarse", 0) != 0);
}
