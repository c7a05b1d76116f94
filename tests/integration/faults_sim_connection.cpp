// Fault injection from the simulator's fault plan: `[sim.faults] drop_connection_after_frames`
// makes the image server drop its client connections once that many frames were scanned. The
// control server must notice, reconnect by itself and receive frames again.
#include <chrono>
#include <fstream>

#include <catch2/catch.hpp>

#include "faults_rig.hpp"

using namespace semservo;
using namespace semservo::faults;

TEST_CASE(
    "faults: sim fault plan drops the image server's connections, the control server reconnects "
    "and frames resume",
    "[integration][faults]") {
  TempDir tmp("sim-drop");
  const auto cfg = tmp.path / "image_server.toml";
  {
    std::ofstream f(cfg);
    f << "[sim]\nspecimen = \"chessboard\"\ndrift = "
         "\"none\"\n[sim.faults]\ndrop_connection_after_frames = 12\n";
  }
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  io.backend.kind = "sim";
  io.backend.real_time = true;
  io.backend.config_file = cfg.string();
  io.initial_params = {{"width", 64}, {"height", 64}, {"dwell_ns", 200}};
  io.shutdown_deadline = 300ms;
  image_server::ImageServer image(io, image_server::make_backend(io.backend));
  auto ip = image.start();
  REQUIRE(ip.ok());

  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  co.link.backoff_initial = 20ms;
  co.link.backoff_max = 200ms;
  co.shutdown_deadline = 300ms;
  control_server::ControlServer control(co, tasks::make_task_service);
  auto cp = control.start();
  REQUIRE(cp.ok());

  client::Client c;
  REQUIRE_FALSE(c.connect("127.0.0.1", *cp));
  auto status = [&] {
    auto s = c.status();
    REQUIRE(s.ok());
    return *s;
  };
  // The drop happens after frame 12 (or at the first frame after the link is up, if the link
  // came up later); the link then reconnects with its backoff.
  REQUIRE(eventually([&] { return status().reconnects() >= 1; }, 15000ms));
  const auto after = status();
  CAPTURE(after.reconnects(), after.frames_received(), image.frames_acquired());
  CHECK(after.reconnects() == 1);  // the plan drops once
  CHECK(image.frames_acquired() >= 12);
  // Frames resume on the new connection: newer sequence numbers arrive and are counted.
  REQUIRE(eventually(
      [&] {
        auto s = status();
        return s.image_server_connected() && s.frames_received() >= after.frames_received() + 5 &&
               s.last_sequence() > after.last_sequence();
      },
      10000ms));
  auto g = c.grab(true, 5s);
  REQUIRE(g.ok());
  CHECK((*g)->header.sequence > 12);
  // No second drop: the link stays up.
  std::this_thread::sleep_for(300ms);
  CHECK(status().reconnects() == 1);
  CHECK(status().image_server_connected());
  control.stop();
  image.stop();
}
