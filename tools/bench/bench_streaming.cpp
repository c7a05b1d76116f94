// Frame streaming on loopback: image server -> control server -> client, both daemons
// in-process with their real network stacks. Frames are pre-rendered so the figures measure the
// transport, not the synthetic renderer.
//   BM_Stream/W/H/BITS/RATE   RATE = frames/s offered by the scanner. frames_per_s and
//                             bytes_per_second are what reached the client; `skipped` counts
//                             offered frames dropped by a drop-oldest queue on the way (an
//                             offered rate above capacity shows up there, not as back-pressure).
// Latency = client receive time - the frame's scan_end_ns (same host, system clock), over the
// timed frames after a 0.5 s warm-up. SEMSERVO_BENCH_TRACE=1 prints every frame over 2 ms.
//   BM_SleepWake              how late a 0.5 ms sleep wakes: the machine's own floor.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <thread>
#include <vector>

#include <spdlog/spdlog.h>

#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/image_server/synthetic_scan_controller.hpp"
#include "semservo/tasks/service.hpp"

using namespace semservo;
using namespace std::chrono_literals;

namespace {

std::int64_t wall_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

/// Replays a few frames rendered once by the synthetic backend, renumbered and re-stamped, at a
/// fixed rate or as fast as asked.
class ReplayScanController final : public hw::ScanController {
 public:
  ReplayScanController(int w, int h, int bits, double rate_hz)
      : period_(1e9 / std::max(rate_hz, 1.0)) {
    image_server::SyntheticScanController::Options o;
    o.real_time = false;
    o.bit_depth = bits;
    image_server::SyntheticScanController s(o);
    (void)s.set("width", w);
    (void)s.set("height", h);
    for (int i = 0; i < 3; ++i) pool_.push_back(*s.acquire());
    next_ = std::chrono::steady_clock::now();
  }
  std::string name() const override { return "replay"; }
  core::Result<double> get(std::string_view) const override { return 0.0; }
  core::Status set(std::string_view, double) override { return {}; }
  std::uint64_t settings_generation() const override { return 0; }
  std::uint64_t next_sequence() const override { return seq_ + 1; }
  core::Result<core::FramePtr> acquire() override {
    {
      next_ += std::chrono::nanoseconds(static_cast<std::int64_t>(period_));
      const auto now = std::chrono::steady_clock::now();
      if (next_ < now - 10ms) next_ = now;  // do not burst to catch up after a stall
      std::this_thread::sleep_until(next_);
    }
    auto f = std::make_shared<core::Frame>();
    const auto& src = pool_[seq_ % pool_.size()];
    f->header = src->header;
    f->image = src->image;  // shared pixels: the transport copies, not the scanner
    f->header.sequence = ++seq_;
    f->header.scan_end_ns = wall_ns();
    f->header.scan_start_ns = f->header.scan_end_ns - 1000;
    return core::FramePtr(std::move(f));
  }

 private:
  double period_;
  std::vector<core::FramePtr> pool_;
  std::uint64_t seq_ = 0;
  std::chrono::steady_clock::time_point next_;
};

void BM_Stream(benchmark::State& state) {
  spdlog::set_level(std::getenv("SEMSERVO_BENCH_LOG")
                        ? spdlog::level::from_str(std::getenv("SEMSERVO_BENCH_LOG"))
                        : spdlog::level::warn);
  const int w = static_cast<int>(state.range(0)), h = static_cast<int>(state.range(1));
  const int bits = static_cast<int>(state.range(2));
  double rate = static_cast<double>(state.range(3));
  if (const char* r = std::getenv("SEMSERVO_BENCH_RATE"))
    rate = std::atof(r);  // override for experiments
  const std::size_t frame_bytes = static_cast<std::size_t>(w) * h * (bits / 8);

  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  image_server::Backend be;
  be.scan = std::make_unique<ReplayScanController>(w, h, bits, rate);
  image_server::ImageServer image(io, std::move(be));
  auto ip = image.start();
  if (!ip) {
    state.SkipWithError(ip.error().message().c_str());
    return;
  }
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  control_server::ControlServer control(co, tasks::make_task_service);
  auto cp = control.start();
  if (!cp) {
    state.SkipWithError(cp.error().message().c_str());
    return;
  }
  client::Client c;
  if (auto st = c.connect("127.0.0.1", *cp)) {
    state.SkipWithError(st.message().c_str());
    return;
  }
  auto q = std::make_shared<core::FrameQueue>(frame_bytes > (8u << 20) ? 4 : 64,
                                              core::QueuePolicy::drop_oldest);
  if (auto st = c.subscribe(q)) {
    state.SkipWithError(st.message().c_str());
    return;
  }
  // Warm up for half a second: connection set-up, the first allocations and the backlog they
  // cause (about 10 ms at 512x512) are start-up, not steady state. Their worst latency is
  // reported apart as warmup_max_ms.
  double warmup_max_ms = 0;
  for (const auto until = std::chrono::steady_clock::now() + 500ms;
       std::chrono::steady_clock::now() < until;) {
    auto f = q->pop(5000ms);
    if (!f) break;
    warmup_max_ms =
        std::max(warmup_max_ms, static_cast<double>(wall_ns() - (*f)->header.scan_end_ns) / 1e6);
  }

  std::vector<double> latency_ms;
  latency_ms.reserve(static_cast<std::size_t>(state.max_iterations));
  std::uint64_t frames = 0, first_seq = 0, last_seq = 0;
  const bool trace = std::getenv("SEMSERVO_BENCH_TRACE") != nullptr;
  const std::int64_t t0 = wall_ns();
  for (auto _ : state) {
    auto f = q->pop(5000ms);
    if (!f) {
      state.SkipWithError("no frame within 5 s");
      break;
    }
    const std::int64_t now = wall_ns();
    latency_ms.push_back(static_cast<double>(now - (*f)->header.scan_end_ns) / 1e6);
    if (trace && latency_ms.back() > 2.0)
      std::fprintf(stderr, "slow t=%.3f s seq=%llu lat=%.2f ms\n", (now - t0) / 1e9,
                   static_cast<unsigned long long>((*f)->header.sequence), latency_ms.back());
    if (!first_seq) first_seq = (*f)->header.sequence;
    last_seq = (*f)->header.sequence;
    ++frames;
  }
  state.SetBytesProcessed(static_cast<std::int64_t>(frames * frame_bytes));
  state.counters["frames_per_s"] =
      benchmark::Counter(static_cast<double>(frames), benchmark::Counter::kIsRate);
  if (!latency_ms.empty()) {
    std::sort(latency_ms.begin(), latency_ms.end());
    auto pct = [&](double p) {
      return latency_ms[std::min(latency_ms.size() - 1,
                                 static_cast<std::size_t>(p * latency_ms.size()))];
    };
    state.counters["p50_ms"] = pct(0.50);
    state.counters["p99_ms"] = pct(0.99);
    state.counters["max_ms"] = latency_ms.back();
    state.counters["warmup_max_ms"] = warmup_max_ms;
  }
  // Frames the scanner produced in the window that never reached the client (dropped by a queue).
  state.counters["skipped"] = static_cast<double>(last_seq - first_seq + 1 - frames);
  state.counters["frame_MB"] = static_cast<double>(frame_bytes) / 1e6;
  c.close();
  control.stop();
  image.stop();
}

/// The platform's floor: how late a thread that sleeps 0.5 ms wakes up, with nothing else
/// running. Every hop of the streaming path is a thread woken by the one before, so a machine
/// whose p99/max here is in milliseconds cannot deliver frames with a lower tail.
void BM_SleepWake(benchmark::State& state) {
  std::vector<double> late_ms;
  late_ms.reserve(static_cast<std::size_t>(state.max_iterations));
  for (auto _ : state) {
    const auto a = std::chrono::steady_clock::now();
    std::this_thread::sleep_for(500us);
    late_ms.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - a).count() -
        0.5);
  }
  std::sort(late_ms.begin(), late_ms.end());
  state.counters["late_p50_ms"] = late_ms[late_ms.size() / 2];
  state.counters["late_p99_ms"] = late_ms[late_ms.size() * 99 / 100];
  state.counters["late_max_ms"] = late_ms.back();
}

}  // namespace

BENCHMARK(BM_SleepWake)->Iterations(6000)->UseRealTime()->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({512, 512, 8, 2000})
    ->Iterations(6000)
    ->UseRealTime()
    ->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({512, 512, 8, 4000})
    ->Iterations(8000)
    ->UseRealTime()
    ->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({2048, 2048, 16, 60})
    ->Iterations(120)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Stream)
    ->Args({4096, 4096, 16, 20})
    ->Iterations(60)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Stream)
    ->Args({4096, 4096, 16, 40})
    ->Iterations(80)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);

BENCHMARK_MAIN();
