/// Fuzzes the control server's Envelope handling end to end: an in-process image server
/// (synthetic, 64x64, virtual time) and an in-process control server with the real task service
/// (runs directory in a scratch folder, no devices), and for each input one client connection
/// that sends the input's messages (or raw bytes) and then a status request. The control server
/// must answer or close in time and keep serving. Parameter passthrough, grabs, subscriptions,
/// task requests, cancels, task status and device commands are all reachable. Tasks still
/// running after an input are cancelled; frame sizes above 256 px are not sent.
#include <chrono>
#include <cstdint>
#include <fstream>
#include <memory>
#include <thread>

#include <spdlog/spdlog.h>

#include "fuzz_support.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/tasks/service.hpp"

namespace {
using namespace semservo;

image_server::ImageServer* g_image = nullptr;
control_server::ControlServer* g_control = nullptr;
tasks::TaskRunner* g_runner = nullptr;
}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  spdlog::set_level(spdlog::level::off);
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  io.backend.real_time = false;
  io.initial_params = {{"width", 64}, {"height", 64}};
  io.shutdown_deadline = std::chrono::milliseconds(200);
  g_image =
      new image_server::ImageServer(io, image_server::make_backend(io.backend));  // stopped at exit
  auto ip = g_image->start();
  if (!ip) fuzz::fail("image server did not start: " + ip.error().message());

  const auto cfg = fuzz::scratch_dir() / "semservo.toml";
  {
    std::ofstream f(cfg);
    f << "[runs]\ndir = \"" << (fuzz::scratch_dir() / "runs").string() << "\"\n";
  }
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  co.link.request_timeout = std::chrono::milliseconds(1000);
  co.session.idle_timeout = std::chrono::milliseconds(2000);
  co.shutdown_deadline = std::chrono::milliseconds(200);
  co.config_file = cfg.string();
  g_control = new control_server::ControlServer(
      co,
      [](control_server::ImageLink& link, const control_server::ControlServerOptions& o)
          -> std::unique_ptr<control_server::TaskService> {
        auto s = tasks::make_runner_task_service(link, o);
        if (!s) fuzz::fail("task service did not start: " + s.error().message());
        g_runner = tasks::runner_of(**s);
        return std::move(*s);
      });
  auto cp = g_control->start();
  if (!cp) fuzz::fail("control server did not start: " + cp.error().message());
  // Let the link connect so passthrough and grabs see a live image server.
  for (int i = 0; i < 200 && !g_control->link().connected(); ++i)
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  fuzz::stop_at_exit([] {
    g_control->stop();
    g_image->stop();
  });
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const auto in = fuzz::daemon_input(data, size);
  fuzz::exchange(g_control->port(), in, std::chrono::milliseconds(3000));
  if (g_runner) g_runner->cancel_all("fuzz input finished");
  (void)g_image->scan().set("width", 64);
  (void)g_image->scan().set("height", 64);
  return 0;
}
