// Fault injection on the serial stage behind a running control server: the NV 40/3 fake on a
// pseudo-terminal goes silent, answers garbage, or hangs up. Each time the manual command and
// the stage-move task report the failure with a reason naming the device and what went wrong,
// within a bounded time, and the control server keeps serving (status, other requests, and
// the stage again once the fake answers properly).
#include <chrono>

#include <catch2/catch.hpp>

#include "faults_rig.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/plants.hpp"

using namespace semservo;
using namespace semservo::faults;

namespace {

net::Envelope stage_command(const std::string& action, std::vector<double> values = {}) {
  net::Envelope e;
  e.mutable_device_command()->set_device("stage");
  e.mutable_device_command()->set_action(action);
  for (double v : values) e.mutable_device_command()->add_values(v);
  e.mutable_device_command()->set_unit("V");
  return e;
}

struct SerialRig {
  std::shared_ptr<hw::InMemoryPiezoPlant> plant = std::make_shared<hw::InMemoryPiezoPlant>();
  hw::FakeNv40 fake{plant};
  std::unique_ptr<FaultRig> rig;
  SerialRig() {
    REQUIRE_FALSE(fake.start());
    RigConfig c;
    c.devices_toml = fmt::format("stage = \"nv40\"\nstage_port = \"{}\"\n", fake.device_path());
    rig = std::make_unique<FaultRig>(c);
    rig->start_image_server();
    rig->start_control_server();
    REQUIRE(rig->service_error().empty());
  }
};

/// Sends a command and returns the reply with how long it took.
std::pair<net::Envelope, std::chrono::milliseconds> timed(client::Client& c, net::Envelope e) {
  const auto t0 = std::chrono::steady_clock::now();
  auto r = c.request(std::move(e), 10s);
  REQUIRE(r.ok());
  return {*r, std::chrono::duration_cast<std::chrono::milliseconds>(
                  std::chrono::steady_clock::now() - t0)};
}

}  // namespace

TEST_CASE(
    "faults: a silent serial stage gives a timeout with a reason, the daemon keeps serving and "
    "recovers",
    "[integration][faults]") {
  SerialRig s;
  auto& c = s.rig->client();
  auto [ok, t_ok] = timed(c, stage_command("move", {12.0}));
  REQUIRE(ok.has_device_reply());
  CHECK(s.plant->voltage_v(0) == Approx(12.0));

  s.fake.set_silent(true);
  auto [r, took] = timed(c, stage_command("move", {20.0}));
  REQUIRE(r.has_status());
  CHECK(r.status().code() == pb::DEADLINE_EXCEEDED);
  CHECK_THAT(r.status().reason(), Catch::Contains("NV40/3 on") && Catch::Contains("no reply"));
  CHECK(took < 3000ms);  // bounded by reply timeout x attempts, not hung
  CHECK(s.rig->control_alive());

  // The same fault through a task: it ends Failed with the driver's reason.
  auto started = FaultRig::start_task(c, "stage-move", {{"x", number(30.0)}});
  REQUIRE(started.has_task_started());
  auto res = s.rig->events().wait(started.task_started().run_id(), 10s);
  REQUIRE(res);
  CHECK(res->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(res->status().reason(), Catch::Contains("no reply"));
  CHECK(s.rig->control_alive());

  // The device answers again: the next command works.
  s.fake.set_silent(false);
  auto [again, t_again] = timed(c, stage_command("move", {14.0}));
  CHECK(again.has_device_reply());
  CHECK(s.plant->voltage_v(0) == Approx(14.0));
}

// A read whose replies are garbled must answer the driver's error: it used to answer a device
// reply with status OK and NaN positions (the read-back errors were swallowed).
TEST_CASE(
    "faults: a garbled serial stage gives a parse error naming the reply, the daemon keeps serving",
    "[integration][faults]") {
  SerialRig s;
  auto& c = s.rig->client();
  s.fake.set_garbage(true);
  auto [r, took] = timed(c, stage_command("read"));
  INFO(r.DebugString());
  REQUIRE(r.has_status());
  CHECK(r.status().code() != pb::OK);
  CHECK_THAT(r.status().reason(), Catch::Contains("NV40/3 on") &&
                                      Catch::Contains("cannot parse reply") &&
                                      Catch::Contains("garbled"));
  CHECK(took < 3000ms);
  auto [m, t_m] = timed(c, stage_command("move", {5.0}));
  REQUIRE(m.has_status());
  CHECK(m.status().code() != pb::OK);
  CHECK(s.rig->control_alive());
  s.fake.set_garbage(false);
  auto [ok, t_ok] = timed(c, stage_command("move", {5.0}));
  CHECK(ok.has_device_reply());
  CHECK(s.plant->voltage_v(0) == Approx(5.0));
}

TEST_CASE(
    "faults: a serial stage that hangs up gives an unavailable error, the daemon keeps serving",
    "[integration][faults]") {
  SerialRig s;
  auto& c = s.rig->client();
  auto [ok, t_ok] = timed(c, stage_command("move", {3.0}));
  REQUIRE(ok.has_device_reply());
  s.fake.hang_up();
  auto [r, took] = timed(c, stage_command("move", {6.0}));
  REQUIRE(r.has_status());
  CHECK(r.status().code() != pb::OK);
  CHECK_FALSE(r.status().reason().empty());
  CHECK(took < 3000ms);
  auto started = FaultRig::start_task(c, "stage-move", {{"x", number(9.0)}});
  REQUIRE(started.has_task_started());
  auto res = s.rig->events().wait(started.task_started().run_id(), 10s);
  REQUIRE(res);
  CHECK(res->state() == pb::TASK_STATE_FAILED);
  CHECK_FALSE(res->status().reason().empty());
  // Frames and parameters are unaffected by the dead stage.
  CHECK(s.rig->control_alive());
  auto g = c.grab(true, 5s);
  CHECK(g.ok());
  CHECK(s.plant->voltage_v(0) == Approx(3.0));  // nothing moved after the hang-up
}
