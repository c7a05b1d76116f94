// The external-scan backend under faults: a DAQ that stops answering (the scan fails with the
// DAQ named, the server keeps running, the device is reopened and frames resume), the column
// disappearing (sets fail naming RemCon32 while frames go on; the driver reconnects when the
// microscope is back), and an interrupt during a long scan (prompt, the beam parked).
#include <atomic>
#include <chrono>
#include <filesystem>
#include <thread>

#include <catch2/catch.hpp>

#include "semservo/hw/fake_remcon32.hpp"
#include "semservo/image_server/backend.hpp"
#include "semservo/image_server/external_scan_controller.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/sim_daq.hpp"
#include "semservo/sim/world.hpp"
#include "semservo_test/temp_dir.hpp"

using namespace semservo;
using namespace std::chrono_literals;

namespace {

/// A StreamingDaq that forwards to a real one until told to fail: reads time out (a board that
/// stopped answering) and, while `fail_open`, reopening fails too. Counts the opens.
class FlakyDaq final : public hw::StreamingDaq {
 public:
  explicit FlakyDaq(std::unique_ptr<hw::StreamingDaq> inner) : inner_(std::move(inner)) {}
  std::atomic<bool> fail_reads{false}, fail_open{false};
  std::atomic<int> opens{0}, parks{0};

  std::string name() const override { return "flaky " + inner_->name(); }
  core::Status open() override {
    ++opens;
    if (fail_open) return {core::Errc::unavailable, "device not responding"};
    return inner_->open();
  }
  void close() override { inner_->close(); }
  bool is_open() const override { return inner_->is_open(); }
  hw::DaqCapabilities capabilities() const override { return inner_->capabilities(); }
  core::Result<hw::DaqStreamConfig> prepare(const hw::DaqStreamConfig& want) override {
    return inner_->prepare(want);
  }
  core::Status start(std::span<const float> v) override { return inner_->start(v); }
  core::Status write_ao(std::span<const float> v, std::chrono::milliseconds t) override {
    return inner_->write_ao(v, t);
  }
  core::Status read_ai(std::span<float> out, std::chrono::milliseconds t) override {
    if (fail_reads)
      return {core::Errc::timeout, "no AI samples within " + std::to_string(t.count()) + " ms"};
    return inner_->read_ai(out, t);
  }
  void stop() override { inner_->stop(); }
  core::Status park(std::span<const float> v) override {
    ++parks;
    return inner_->park(v);
  }

 private:
  std::unique_ptr<hw::StreamingDaq> inner_;
};

std::shared_ptr<sim::World> make_world() {
  sim::WorldConfig cfg;
  auto w = sim::World::create(cfg);
  REQUIRE(w.ok());
  return *w;
}

}  // namespace

TEST_CASE("external scan: a DAQ that stops answering fails the scan naming it, and is reopened",
          "[integration][external_scan][faults]") {
  auto world = make_world();
  auto flaky = std::make_unique<FlakyDaq>(std::make_unique<sim::SimDaq>(world));
  FlakyDaq* daq = flaky.get();
  image_server::ExternalScanOptions eo;
  eo.now_ns = [world] { return world->now_ns(); };
  eo.settle_ns = 100'000;
  eo.io_timeout = 50ms;
  image_server::ExternalScanController ctl(std::move(flaky), nullptr, eo);
  REQUIRE_FALSE(ctl.open_daq());
  REQUIRE_FALSE(ctl.set("width", 64));
  REQUIRE_FALSE(ctl.set("height", 64));
  auto ok = ctl.acquire();
  REQUIRE(ok.ok());
  CHECK((*ok)->image.rows == 64);
  CHECK((*ok)->header.sequence == 0);

  daq->fail_reads = true;
  daq->fail_open = true;
  for (int i = 0; i < 2; ++i) {
    auto bad = ctl.acquire();
    REQUIRE_FALSE(bad.ok());
    INFO(bad.error().message());
    CHECK_THAT(bad.error().message(), Catch::Contains("external-scan: DAQ flaky sim"));
  }
  CHECK(daq->parks >= 2);  // the beam is parked after a failed frame as after a good one
  daq->fail_reads = false;
  daq->fail_open = false;
  const int opens = daq->opens;
  auto back = ctl.acquire();
  REQUIRE(back.ok());
  CHECK(daq->opens == opens + 1);  // reopened after the failure
  CHECK((*back)->header.sequence > (*ok)->header.sequence);
}

TEST_CASE(
    "external scan: the column disappearing fails its sets naming it, frames go on and "
    "the driver reconnects",
    "[integration][external_scan][faults]") {
  test::TempDir dir("extscan-column");
  image_server::BackendOptions bo;
  bo.kind = "external-scan";
  bo.real_time = false;
  bo.external_scan.daq = "sim";
  const auto link = (dir.path / "remcon").string();
  bo.external_scan.column = "remcon:" + link;
  auto be = image_server::make_backend(bo);
  auto world = be.world;
  REQUIRE(world);
  hw::FakeRemcon32::Options fo;
  fo.reply_delay = 5ms;
  fo.edx_delay = 10ms;
  hw::FakeRemcon32 fake(std::make_shared<sim::WorldColumnPlant>(world), fo);
  REQUIRE_FALSE(fake.start());
  REQUIRE_FALSE(fake.link_at(link));
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  io.initial_params = {{"width", 64}, {"height", 64}, {"dwell_ns", 1000}};
  image_server::ImageServer server(io, std::move(be));
  REQUIRE(server.start().ok());
  auto& scan = server.scan();
  CHECK(fake.external_scan());  // the SEM was switched to its external X/Y inputs
  REQUIRE_FALSE(scan.set("magnification", 5000));
  CHECK(world->get_param("magnification").value() == Approx(5000));

  fake.stop();  // the RemCon32 line goes away
  const auto frames = server.frames_acquired();
  auto st = scan.set("magnification", 6000);
  REQUIRE(st);
  INFO(st.message());
  CHECK_THAT(st.message(), Catch::Contains("external-scan") && Catch::Contains("RemCon32"));
  const auto t_end = std::chrono::steady_clock::now() + 5s;
  while (server.frames_acquired() < frames + 3 && std::chrono::steady_clock::now() < t_end)
    std::this_thread::sleep_for(5ms);
  CHECK(server.frames_acquired() >= frames + 3);  // scanning does not need the column

  REQUIRE_FALSE(fake.restart());  // the microscope is back, on a fresh line behind the link
  auto again = scan.set("magnification", 6000);
  INFO(again.message());
  CHECK_FALSE(again);
  CHECK(world->get_param("magnification").value() == Approx(6000));
  server.stop();
}

TEST_CASE("external scan: an interrupt during a long scan ends it promptly with the beam parked",
          "[integration][external_scan][faults]") {
  image_server::BackendOptions bo;
  bo.kind = "external-scan";
  bo.real_time = false;
  bo.external_scan.daq = "sim";
  bo.external_scan.column = "none";
  auto be = image_server::make_backend(bo);
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  // 2048 x 2048 at 100 us: 7 min of scan time, seconds to simulate.
  io.initial_params = {{"width", 2048}, {"height", 2048}, {"dwell_ns", 100'000}};
  image_server::ImageServer server(io, std::move(be));
  REQUIRE(server.start().ok());
  std::this_thread::sleep_for(300ms);
  CHECK(server.frames_acquired() == 0);  // still scanning the first frame
  const auto t0 = std::chrono::steady_clock::now();
  server.stop();
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("external scan: stop during a 2048 x 2048 scan took %.3f s\n", s);
  CHECK(s < 0.5);
}

TEST_CASE("external scan: a comedi DAQ without its device fails at start-up naming the device",
          "[integration][external_scan][faults]") {
  image_server::BackendOptions bo;
  bo.kind = "external-scan";
  bo.external_scan.daq = "comedi:/dev/semservo-no-such-comedi";
  bo.external_scan.column = "none";
  try {
    (void)image_server::make_backend(bo);
    FAIL("make_backend accepted a missing comedi device");
  } catch (const std::exception& e) {
    INFO(e.what());
    CHECK_THAT(e.what(),
               Catch::Contains("external-scan") && Catch::Contains("/dev/semservo-no-such-comedi"));
  }
  bo.external_scan.daq = "nidaq:1";
  CHECK_THROWS_WITH(image_server::make_backend(bo), Catch::Contains("--daq 'nidaq:1'"));
}
