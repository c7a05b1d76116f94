// End-to-end control-loop latency: from the end of a frame's scan (its scan_end_ns, wall clock,
// stamped by the image server) to the moment the stage command computed from it is written to
// the serial line. The path is the real one: image server -> TCP -> control server's image link
// -> a loop thread waiting for the frame (as a task does) -> phase correlation against the
// reference -> Fourier servo law -> NV 40/3 driver formatting and writing `set` commands (to a
// scripted line, so no serial transmission time is included). Manual time = that latency; the
// counters split it into delivery (scan end -> frame in the loop) and compute+command; p50_ms,
// p99_ms and max_ms are the latency's distribution over the run.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <memory>
#include <vector>

#include <spdlog/spdlog.h>

#include "bench_common.hpp"
#include "semservo/control/servo.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/stub_serial_line.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/tasks/service.hpp"
#include "semservo/vision/registration.hpp"

namespace {
using namespace semservo;
using namespace std::chrono_literals;

std::int64_t wall_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::unique_ptr<hw::StubSerialLine> nv40_line() {
  auto line = std::make_unique<hw::StubSerialLine>();
  line->responder = [](const std::string& req) -> std::optional<std::string> {
    if (req == "ERR?") return std::string("ERROR,\"OK. No error.\"");
    if (req.rfind("rk,", 0) == 0) return "rk," + req.substr(3) + ",50.000";
    return std::nullopt;
  };
  return line;
}

void BM_LoopLatency_ScanEndToCommand(benchmark::State& state) {
  spdlog::set_level(spdlog::level::warn);
  const int n = static_cast<int>(state.range(0));
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  io.backend.real_time = true;
  io.initial_params = {{"width", n}, {"height", n}, {"dwell_ns", 50}};
  image_server::ImageServer image(io, image_server::make_backend(io.backend));
  auto ip = image.start();
  if (!ip) {
    state.SkipWithError(ip.error().message().c_str());
    return;
  }
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  control_server::ControlServer control(co, tasks::make_task_service);
  if (!control.start()) {
    state.SkipWithError("control server did not start");
    return;
  }
  auto first = control.link().wait_for_frame(0, 0, 5000ms);
  if (!first) {
    state.SkipWithError(first.error().message().c_str());
    return;
  }
  hw::Nv40Config cfg;
  cfg.check_errors_after_set = false;  // one write per command, as a fast loop would run
  hw::Nv40SerialStage stage(nv40_line(), cfg);
  std::int64_t command_ns = 0;
  stage.on_command = [&](const std::string& c) {
    if (c.rfind("set,", 0) == 0 && command_ns == 0) command_ns = wall_ns();
  };
  (void)stage.connect();
  (void)stage.enable();
  vision::Registrar reg;
  reg.set_reference((*first)->image);
  control::StageImageCalibration cal;
  cal.px_per_um = Eigen::Matrix2d::Identity() * 4.0;
  control::FourierServo law(cal);
  std::uint64_t last = (*first)->header.sequence;
  double delivery_s = 0, compute_s = 0;
  std::vector<double> latency_ms;
  double target_v = 50.0;
  for (auto _ : state) {
    auto f = control.link().wait_for_frame(last, 0, 5000ms);
    if (!f) {
      state.SkipWithError(f.error().message().c_str());
      break;
    }
    const std::int64_t got_ns = wall_ns();
    last = (*f)->header.sequence;
    auto r = reg.register_frame((*f)->image);
    control::MeasuredMotion m;
    m.dx_px = r.dx_px;
    m.dy_px = r.dy_px;
    auto step = law.step(m, 0.03);
    // Alternate the sign so the stage stays in range; the command always changes the output.
    target_v = (target_v > 50.0 ? 49.0 : 51.0) + std::clamp(step.d_um.x(), -0.5, 0.5);
    command_ns = 0;
    (void)stage.set_voltage_v(0, target_v);
    const double latency = static_cast<double>(command_ns - (*f)->header.scan_end_ns) * 1e-9;
    delivery_s += static_cast<double>(got_ns - (*f)->header.scan_end_ns) * 1e-9;
    compute_s += static_cast<double>(command_ns - got_ns) * 1e-9;
    state.SetIterationTime(latency);
    latency_ms.push_back(latency * 1e3);
  }
  const double it = static_cast<double>(std::max<std::int64_t>(1, state.iterations()));
  state.counters["delivery_ms"] = delivery_s / it * 1e3;
  state.counters["compute_command_ms"] = compute_s / it * 1e3;
  if (!latency_ms.empty()) {
    std::sort(latency_ms.begin(), latency_ms.end());
    const auto at = [&](double q) {
      return latency_ms[std::min(
          latency_ms.size() - 1,
          static_cast<std::size_t>(q * static_cast<double>(latency_ms.size())))];
    };
    state.counters["p50_ms"] = at(0.50);
    state.counters["p99_ms"] = at(0.99);
    state.counters["max_ms"] = latency_ms.back();
  }
  control.stop();
  image.stop();
}
BENCHMARK(BM_LoopLatency_ScanEndToCommand)
    ->Arg(512)
    ->Arg(1024)
    ->Iterations(semservo::bench::iterations(300))
    ->UseManualTime()
    ->Unit(benchmark::kMillisecond);

}  // namespace

SEMSERVO_BENCH_MAIN()
