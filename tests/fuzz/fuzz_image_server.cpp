/// Fuzzes the image server's Envelope handling end to end: an in-process ImageServer (synthetic
/// backend, 64x64 frames, virtual time) on an ephemeral loopback port, and for each input one
/// connection that sends the input's messages (or raw bytes) followed by a status request. The
/// daemon must answer or close within the budget, never crash, and keep serving the next input.
/// Frame sizes above 256 px are not sent (they only make the fuzzer slow, not the server wrong);
/// the size is reset after each input.
#include <chrono>
#include <cstdint>
#include <memory>

#include <spdlog/spdlog.h>

#include "fuzz_support.hpp"
#include "semservo/image_server/image_server.hpp"

namespace {
using namespace semservo;

image_server::ImageServer* g_server = nullptr;
}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  spdlog::set_level(spdlog::level::off);
  image_server::ImageServerOptions o;
  o.listen = {"127.0.0.1", 0};
  o.backend.real_time = false;
  o.initial_params = {{"width", 64}, {"height", 64}};
  o.session.idle_timeout = std::chrono::milliseconds(2000);
  o.shutdown_deadline = std::chrono::milliseconds(200);
  g_server =
      new image_server::ImageServer(o, image_server::make_backend(o.backend));  // stopped at exit
  auto port = g_server->start();
  if (!port) fuzz::fail("image server did not start: " + port.error().message());
  fuzz::stop_at_exit([] { g_server->stop(); });
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const auto in = fuzz::daemon_input(data, size);
  fuzz::exchange(g_server->port(), in, std::chrono::milliseconds(3000));
  (void)g_server->scan().set("width", 64);
  (void)g_server->scan().set("height", 64);
  return 0;
}
