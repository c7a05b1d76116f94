// The RemCon32 driver -> PTY -> fake SEM -> simulated World, directly and as the image server
// hosts it (DIR/remcon, devices.json).
#include <catch2/catch.hpp>

#include <unistd.h>

#include <filesystem>
#include <fstream>

#include <nlohmann/json.hpp>

#include "semservo/hw/fake_remcon32.hpp"
#include "semservo/hw/remcon_column.hpp"
#include "semservo/image_server/fake_devices_host.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/world.hpp"

using namespace semservo;
namespace fs = std::filesystem;

TEST_CASE("RemCon32 driver -> PTY -> fake SEM -> simulated World", "[unit][remcon][sim]") {
  auto world = std::make_shared<sim::World>(sim::WorldConfig{});
  hw::FakeRemcon32 fake(std::make_shared<sim::WorldColumnPlant>(world));
  REQUIRE_FALSE(fake.start());
  hw::RemconColumn col(hw::make_asio_serial_line(fake.device_path()));
  REQUIRE_FALSE(col.connect());
  const std::pair<const char*, double> sets[] = {
      {"magnification", 12000},  {"wd_mm", 7.5},
      {"probe_current_pa", 400}, {"stigmator_x", 5},
      {"stigmator_y", -3},       {"brightness", 40},
      {"contrast", 55},          {"scan_rotation_deg", 30},
      {"aperture_um", 50}};
  for (const auto& [name, value] : sets) {
    INFO(name);
    auto st = col.set(name, value);
    INFO(st.message());
    REQUIRE_FALSE(st);
    CHECK(world->get_param(name).value() == Approx(value).margin(1e-3));
    CHECK(col.get(name).value() == Approx(value).margin(1e-3));
  }
  // The World refuses what its own limits refuse; the fake turns that into 603.
  auto r = col.command("MAG 5");
  REQUIRE_FALSE(r);
  CHECK(r.error().message().find("error 603") != std::string::npos);
  CHECK(world->get_param("magnification").value() == Approx(12000));
}

TEST_CASE("The image server hosts the RemCon32 fake at DIR/remcon on its World",
          "[unit][remcon][sim]") {
  auto world = std::make_shared<sim::World>(sim::WorldConfig{});
  const fs::path dir =
      fs::temp_directory_path() / ("semservo-remcon-host-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  auto host = image_server::FakeDevicesHost::start(world, dir.string());
  INFO(host.error().message());
  REQUIRE(host);
  REQUIRE(fs::is_symlink(dir / "remcon"));
  std::ifstream f(dir / "devices.json");
  const auto j = nlohmann::json::parse(f);
  CHECK(j.at("remcon").get<std::string>() == host.value()->remcon_path());
  CHECK(fs::read_symlink(dir / "remcon").string() == host.value()->remcon_path());

  auto col = hw::make_remcon_column("remcon:" + (dir / "remcon").string());
  REQUIRE(col);
  auto st = col.value()->connect();
  INFO(st.message());
  REQUIRE_FALSE(st);
  REQUIRE_FALSE(col.value()->set("magnification", 3300));
  CHECK(world->get_param("magnification").value() == Approx(3300));
  host.value()->stop();
  fs::remove_all(dir);
}
