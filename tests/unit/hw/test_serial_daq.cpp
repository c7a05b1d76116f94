// The DAQ bridge (hw::SerialDaq, semservo's line protocol) against its PTY fake serving the fake
// USB-6008: the FT-G32 gripper driven through it as through the DAQ itself, the DAQ's refusals
// passed on, and silence, garbage and hang-up as errors naming the bridge.
#include <catch2/catch.hpp>

#include <chrono>
#include <cmath>

#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/ftg32_daq_gripper.hpp"
#include "semservo/hw/serial_daq.hpp"

using namespace semservo;
using namespace std::chrono_literals;

namespace {
struct BridgeRig {
  std::shared_ptr<hw::InMemoryGripperPlant> plant = std::make_shared<hw::InMemoryGripperPlant>();
  std::shared_ptr<hw::FakeDaq> usb = std::make_shared<hw::FakeDaq>(plant);
  hw::FakeSerialDaq fake{usb};
  std::shared_ptr<hw::SerialDaq> daq;
  BridgeRig() {
    REQUIRE_FALSE(fake.start());
    hw::SerialConfig c;
    c.baud = 115200;
    c.flow = hw::FlowControl::none;
    daq = std::make_shared<hw::SerialDaq>(hw::make_asio_serial_line(fake.device_path(), c), 300ms);
  }
};
}  // namespace

TEST_CASE("DAQ bridge: the FT-G32 over a PTY as over the DAQ", "[unit][devices]") {
  BridgeRig rig;
  hw::FtG32DaqGripper gripper(rig.daq);
  REQUIRE_FALSE(gripper.connect());
  CHECK_THAT(rig.daq->name(),
             Catch::Contains(rig.fake.device_path()) && Catch::Contains("USB-6008 fake"));
  CHECK(rig.daq->ao_range_v().max_v == 5.0);
  CHECK(rig.daq->ai_range_v().min_v == -10.0);
  REQUIRE_FALSE(gripper.enable());
  REQUIRE_FALSE(gripper.tare());
  auto w = gripper.set_opening_um(20.0);
  REQUIRE(w.ok());
  CHECK(rig.plant->opening_um() == Approx(20.0).margin(0.05));
  // Close on a 12 um object to 8 um: 4 um squeeze at 2 uN/um = 8 uN, read back through the bridge.
  rig.plant->set_object_width_um(12.0);
  REQUIRE(gripper.set_opening_um(8.0).ok());
  auto f = gripper.force_un();
  REQUIRE(f.ok());
  CHECK(*f == Approx(8.0).margin(0.3));
  const auto sent = rig.fake.requests();
  REQUIRE(sent.size() >= 4);
  CHECK(sent[0] == "ID?");
  CHECK(sent[1] == "RANGE?");
}

TEST_CASE("DAQ bridge: refusals, silence, garbage and hang-up are errors", "[unit][devices]") {
  BridgeRig rig;
  REQUIRE_FALSE(rig.daq->open());
  auto refused = rig.daq->write_analog_v(0, 7.0);  // the 6008's AO spans 0..5 V
  REQUIRE(refused);
  CHECK_THAT(refused.message(), Catch::Contains("refused") && Catch::Contains("outside"));
  auto no_channel = rig.daq->read_analog_v(9);
  REQUIRE_FALSE(no_channel.ok());
  CHECK_THAT(no_channel.error().message(), Catch::Contains("ai9"));
  auto v = rig.daq->read_analog_v(0);
  REQUIRE(v.ok());
  CHECK(std::isfinite(*v));

  rig.fake.set_garbage(true);
  auto g = rig.daq->read_analog_v(0);
  REQUIRE_FALSE(g.ok());
  CHECK(g.error().code == core::make_error_code(core::Errc::protocol_error));
  rig.fake.set_garbage(false);
  rig.fake.set_silent(true);
  auto s = rig.daq->write_analog_v(0, 1.0);
  REQUIRE(s);
  CHECK(s.code == core::make_error_code(core::Errc::timeout));
  CHECK_THAT(s.message(), Catch::Contains("DAQ bridge on") && Catch::Contains("no reply"));
  rig.fake.set_silent(false);
  rig.fake.hang_up();
  auto h = rig.daq->read_analog_v(0);
  REQUIRE_FALSE(h.ok());
  rig.daq->close();
  CHECK_FALSE(rig.daq->is_open());
  CHECK(rig.daq->read_analog_v(0).error().code ==
        core::make_error_code(core::Errc::failed_precondition));
}
