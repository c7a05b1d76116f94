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
//   BM_StreamCapacity/W/H/BITS/N  the most frames/s delivered with no drop over >= N frames,
//                             the offered rate searched (see the function).
#include <benchmark/benchmark.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <spdlog/spdlog.h>

#include "bench_common.hpp"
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
  /// rate_hz = 0: unpaced, a frame as soon as asked.
  ReplayScanController(int w, int h, int bits, double rate_hz) {
    set_rate(rate_hz);
    image_server::SyntheticScanController::Options o;
    o.real_time = false;
    o.bit_depth = bits;
    image_server::SyntheticScanController s(o);
    (void)s.set("width", w);
    (void)s.set("height", h);
    for (int i = 0; i < 3; ++i) pool_.push_back(*s.acquire());
    next_ = std::chrono::steady_clock::now();
  }
  /// Changes the offered rate (frames/s; 0 = unpaced) while the scanner runs.
  void set_rate(double rate_hz) { period_ns_ = rate_hz > 0 ? 1e9 / rate_hz : 0.0; }
  std::string name() const override { return "replay"; }
  core::Result<double> get(std::string_view) const override { return 0.0; }
  core::Status set(std::string_view, double) override { return {}; }
  std::uint64_t settings_generation() const override { return 0; }
  std::uint64_t next_sequence() const override { return seq_ + 1; }
  core::Result<core::FramePtr> acquire() override {
    if (const double period = period_ns_; period > 0) {
      next_ += std::chrono::nanoseconds(static_cast<std::int64_t>(period));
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
  std::atomic<double> period_ns_{0};
  std::vector<core::FramePtr> pool_;
  std::uint64_t seq_ = 0;
  std::chrono::steady_clock::time_point next_;
};

/// The image server (replaying frames), the control server and a subscribed client, started.
struct StreamRig {
  ReplayScanController* scanner = nullptr;  // owned by the image server
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  client::Client client;
  std::shared_ptr<core::FrameQueue> queue;
  std::size_t frame_bytes = 0;

  /// Starts the pair and subscribes; an empty string on success, else what failed.
  std::string start(int w, int h, int bits, double rate) {
    spdlog::set_level(std::getenv("SEMSERVO_BENCH_LOG")
                          ? spdlog::level::from_str(std::getenv("SEMSERVO_BENCH_LOG"))
                          : spdlog::level::warn);
    frame_bytes = static_cast<std::size_t>(w) * static_cast<std::size_t>(h) *
                  static_cast<std::size_t>(bits / 8);
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    image_server::Backend be;
    auto scan = std::make_unique<ReplayScanController>(w, h, bits, rate);
    scanner = scan.get();
    be.scan = std::move(scan);
    image = std::make_unique<image_server::ImageServer>(io, std::move(be));
    auto ip = image->start();
    if (!ip) return ip.error().message();
    control_server::ControlServerOptions co;
    co.listen = {"127.0.0.1", 0};
    co.link.image_server = {"127.0.0.1", *ip};
    control = std::make_unique<control_server::ControlServer>(co, tasks::make_task_service);
    auto cp = control->start();
    if (!cp) return cp.error().message();
    if (auto st = client.connect("127.0.0.1", *cp)) return st.message();
    queue = std::make_shared<core::FrameQueue>(frame_bytes > (8u << 20) ? 4 : 64,
                                               core::QueuePolicy::drop_oldest);
    if (auto st = client.subscribe(queue)) return st.message();
    return {};
  }
  /// Receives and discards frames for `d`; returns the worst latency seen (ms), -1 on a 5 s gap.
  double drain(std::chrono::milliseconds d) {
    double worst = 0;
    for (const auto until = std::chrono::steady_clock::now() + d;
         std::chrono::steady_clock::now() < until;) {
      auto f = queue->pop(5000ms);
      if (!f) return -1;
      worst = std::max(worst, static_cast<double>(wall_ns() - (*f)->header.scan_end_ns) / 1e6);
    }
    return worst;
  }
  ~StreamRig() {
    client.close();
    if (control) control->stop();
    if (image) image->stop();
  }
};

void BM_Stream(benchmark::State& state) {
  const int w = static_cast<int>(state.range(0)), h = static_cast<int>(state.range(1));
  const int bits = static_cast<int>(state.range(2));
  double rate = static_cast<double>(state.range(3));
  if (const char* r = std::getenv("SEMSERVO_BENCH_RATE"))
    rate = std::atof(r);  // override for experiments
  StreamRig rig;
  if (const std::string e = rig.start(w, h, bits, rate); !e.empty()) {
    state.SkipWithError(e.c_str());
    return;
  }
  const std::size_t frame_bytes = rig.frame_bytes;
  auto& q = rig.queue;
  // Warm up for half a second: connection set-up, the first allocations and the backlog they
  // cause (about 10 ms at 512x512) are start-up, not steady state. Their worst latency is
  // reported apart as warmup_max_ms.
  const double warmup_max_ms = rig.drain(500ms);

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
}

/// What one receiving window saw: frames, the offered frames lost on the way, its duration.
struct Window {
  std::uint64_t frames = 0, drops = 0;
  double seconds = 0;
  bool ok = true;
};

/// Receives at least `min_frames` and for at least `min_s` seconds; drops = sequence numbers the
/// client never saw between the window's first and last frame.
Window receive(StreamRig& rig, std::uint64_t min_frames, double min_s) {
  Window w;
  std::uint64_t first = 0, last = 0;
  const auto t0 = std::chrono::steady_clock::now();
  while (w.frames < min_frames ||
         std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < min_s) {
    auto f = rig.queue->pop(5000ms);
    if (!f) {
      w.ok = false;
      break;
    }
    if (!first) first = (*f)->header.sequence;
    last = (*f)->header.sequence;
    ++w.frames;
  }
  w.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (w.frames > 0) w.drops = last - first + 1 - w.frames;
  return w;
}

/// One offered rate held past its backlog (`settle` discarded), then measured.
Window at_rate(StreamRig& rig, double fps, std::chrono::milliseconds settle,
               std::uint64_t min_frames, double min_s) {
  rig.scanner->set_rate(fps);
  if (rig.drain(settle) < 0) return Window{0, 0, 0, false};
  return receive(rig, min_frames, min_s);
}

/// The delivered rate of a drop-free window, 0 when it dropped a frame (or got none).
double drop_free_fps(const Window& w) {
  return w.ok && w.drops == 0 && w.frames > 0 ? static_cast<double>(w.frames) / w.seconds : 0.0;
}

/// Confirmation attempts, each 1.2x below the last, before the capacity reads 0.
constexpr int kMaxConfirmations = 6;

/// Streaming capacity, with the offered rate searched rather than set (an unpaced scanner takes
/// a core from the network threads on 2 cores). Steps up by 20 % from 500 MB/s worth of frames,
/// each step held past its backlog (0.3 s discarded) and measured over >= 20 frames and >= 1 s,
/// until a step drops a frame or delivers no more than the best step so far (the pair, or the
/// scanner's pacing on a loaded machine, is saturated); the best step's offered rate (stepping
/// down from the start rate when even that dropped) is then confirmed over >= range(3) frames and
/// >= 2 s, stepping down 1.2x after a confirmation that dropped (at most kMaxConfirmations
/// windows, `confirmations`). capacity_fps / capacity_GBps = the confirmed window's delivered rate
/// (a lower bound of the capacity, within one step), frames = its length, drops = its lost frames
/// (0 unless every confirmation dropped, then capacity_fps = 0); first_fail_fps = the offered
/// rate of the step that ended the search.
void BM_StreamCapacity(benchmark::State& state) {
  const int w = static_cast<int>(state.range(0)), h = static_cast<int>(state.range(1));
  const int bits = static_cast<int>(state.range(2));
  const bool smoke = semservo::bench::smoke();
  const auto min_frames = static_cast<std::uint64_t>(smoke ? 5 : state.range(3));
  const double step_s = smoke ? 0.1 : 1.0;
  const auto settle = smoke ? 50ms : 300ms;
  const double start_fps = 5e8 / (static_cast<double>(w) * h * (bits / 8));
  StreamRig rig;
  if (const std::string e = rig.start(w, h, bits, start_fps); !e.empty()) {
    state.SkipWithError(e.c_str());
    return;
  }
  for (auto _ : state) {
    if (rig.drain(smoke ? 100ms : 500ms) < 0) {
      state.SkipWithError("no frame within 5 s");
      return;
    }
    double good = 0, best = 0, fail = 0;
    for (double r = start_fps; r < start_fps * 40 && (!smoke || r < start_fps * 1.5); r *= 1.2) {
      const double fps = drop_free_fps(at_rate(rig, r, settle, 20, step_s));
      if (fps <= best * 1.01) {
        fail = r;
        break;
      }
      good = r;
      best = fps;
    }
    // Even the start rate dropped: step down (short windows) until a rate is drop-free.
    for (double r = start_fps / 1.2; good == 0 && r > start_fps / 10; r /= 1.2)
      if (drop_free_fps(at_rate(rig, r, settle, 20, step_s)) > 0) good = r;
    if (good == 0) good = start_fps / 10;
    // A short step can pass where the long confirmation drops (a stall of the machine); then
    // step down and confirm again, so the figure is the highest rate that held, not 0.
    Window conf;
    int confirmations = 0;
    while (true) {
      conf = at_rate(rig, good, settle, min_frames, 2 * step_s);
      ++confirmations;
      if (!conf.ok) {
        state.SkipWithError("no frame within 5 s");
        return;
      }
      if (conf.drops == 0 || confirmations == kMaxConfirmations) break;
      good /= 1.2;
    }
    const double fps = conf.drops == 0 ? static_cast<double>(conf.frames) / conf.seconds : 0.0;
    state.counters["confirmations"] = confirmations;
    state.counters["offered_fps"] = good;
    state.counters["first_fail_fps"] = fail;
    state.counters["capacity_fps"] = fps;
    state.counters["capacity_GBps"] = fps * static_cast<double>(rig.frame_bytes) / 1e9;
    state.counters["frames"] = static_cast<double>(conf.frames);
    state.counters["drops"] = static_cast<double>(conf.drops);
    state.counters["frame_MB"] = static_cast<double>(rig.frame_bytes) / 1e6;
  }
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

BENCHMARK(BM_SleepWake)
    ->Iterations(semservo::bench::iterations(6000))
    ->UseRealTime()
    ->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({512, 512, 8, 2000})
    ->Iterations(semservo::bench::iterations(6000))
    ->UseRealTime()
    ->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({512, 512, 8, 4000})
    ->Iterations(semservo::bench::iterations(8000))
    ->UseRealTime()
    ->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Stream)
    ->Args({2048, 2048, 16, 60})
    ->Iterations(semservo::bench::iterations(120))
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Stream)
    ->Args({4096, 4096, 16, 20})
    ->Iterations(semservo::bench::iterations(60))
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Stream)
    ->Args({4096, 4096, 16, 40})
    ->Iterations(semservo::bench::iterations(80))
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);

BENCHMARK(BM_StreamCapacity)
    ->Args({512, 512, 8, 4000})
    ->Args({4096, 4096, 16, 200})
    ->Iterations(1)
    ->UseRealTime()
    ->Unit(benchmark::kMillisecond);

SEMSERVO_BENCH_MAIN()
