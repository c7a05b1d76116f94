// The fake amplifier wired to the simulated World: driver voltages move the simulated stage.
#include <catch2/catch.hpp>

#include "semservo/hw/fake_mm3a.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/sim/plants.hpp"

using namespace semservo;

TEST_CASE("NV40 driver -> PTY -> fake NV40 -> simulated stage", "[unit][devices][sim]") {
  auto world = std::make_shared<sim::World>(sim::WorldConfig{});
  hw::FakeNv40 fake(std::make_shared<sim::SimPiezoPlant>(world));
  REQUIRE_FALSE(fake.start());
  hw::Nv40SerialStage stage(hw::make_asio_serial_line(fake.device_path()));
  REQUIRE_FALSE(stage.connect());
  REQUIRE_FALSE(stage.enable());
  const double x0 = world->true_stage_um()[0];
  auto v = stage.set_voltage_v(0, 40.0);
  REQUIRE(v.ok());
  CHECK(world->stage_voltage_v(0) == Approx(40.0));
  world->advance_time_s(0.5);
  const double x1 = world->true_stage_um()[0];
  // About 0.67 um/V over 60 V, give or take the hysteresis loop.
  CHECK(x1 - x0 > 25.0);
  CHECK(x1 - x0 < 55.0);
  CHECK(world->truth().stage_voltage_v[0] == Approx(40.0));
  // The simulated TRITOR has no sensor: closed loop is refused by the amplifier.
  CHECK(stage.set_closed_loop(0, true));
}

TEST_CASE("MM3A driver -> PTY -> fake MM3A -> simulated manipulator", "[unit][devices][sim]") {
  auto world = std::make_shared<sim::World>(sim::WorldConfig{});
  hw::FakeMm3a fake(std::make_shared<sim::SimManipulatorPlant>(world));
  REQUIRE_FALSE(fake.start());
  hw::Mm3aSerialManipulator arm(
      hw::make_asio_serial_line(fake.device_path(), hw::mm3a_serial_config()));
  REQUIRE_FALSE(arm.connect());
  REQUIRE_FALSE(arm.enable());
  const auto g0 = world->truth().gripper_um;
  REQUIRE(arm.move_steps(0, 200).ok());
  const auto g1 = world->truth().gripper_um;
  CHECK(g1[0] - g0[0] == Approx(200 * 0.05).margin(1e-6));  // the simulator's 50 nm per step
}
