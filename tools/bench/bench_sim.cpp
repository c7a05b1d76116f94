// Simulator render speed: frames of flat specimens with probe blur and noise, compared with the
// scan time the frame simulates (thesis eq. 2.2) at the default dwell. OpenCV is pinned to one
// thread; cpu_ms is the process CPU time per frame (every thread counted), as is the row's CPU
// column (MeasureProcessCPUTime).
#include <benchmark/benchmark.h>

#include "bench_common.hpp"
#include "semservo/sim/world.hpp"

using namespace semservo;

namespace {

/// Process CPU time (every thread the render may use), ms. OpenCV is pinned to one thread.
double cpu_ms_now() { return semservo::bench::process_cpu_s() * 1e3; }

/// One warm-up frame, then process CPU time per acquire() as `cpu_ms`.
void time_acquire(benchmark::State& state, sim::World& w) {
  (void)w.acquire();
  double cpu_ms = 0;
  for (auto _ : state) {
    const double c0 = cpu_ms_now();
    benchmark::DoNotOptimize(w.acquire());
    cpu_ms += cpu_ms_now() - c0;
  }
  state.counters["cpu_ms"] = cpu_ms / static_cast<double>(state.iterations());
}

void render(benchmark::State& state, const char* specimen) {
  sim::WorldConfig cfg;
  cfg.specimen = specimen;
  sim::World w(cfg);
  const auto n = static_cast<double>(state.range(0));
  (void)w.set_param("width", n);
  (void)w.set_param("height", n);
  (void)w.acquire();  // warm caches and lazy tables
  double scan_s = 0, cpu_ms = 0;
  for (auto _ : state) {
    const double c0 = cpu_ms_now();
    auto f = w.acquire();
    cpu_ms += cpu_ms_now() - c0;
    if (!f) state.SkipWithError(f.error().message().c_str());
    benchmark::DoNotOptimize(f);
    scan_s = ((*f)->header.scan_end_ns - (*f)->header.scan_start_ns) * 1e-9;
  }
  state.counters["scan_ms"] = scan_s * 1e3;  // what a real scan of this frame would take
  state.counters["cpu_ms"] = cpu_ms / static_cast<double>(state.iterations());  // one core
  state.counters["px_per_s"] =
      benchmark::Counter(n * n, benchmark::Counter::kIsIterationInvariantRate);
}

void BM_render_gold_on_carbon(benchmark::State& s) { render(s, "gold_on_carbon"); }
void BM_render_chessboard(benchmark::State& s) { render(s, "chessboard"); }
void BM_render_microparts(benchmark::State& s) { render(s, "microparts"); }
void BM_render_gripper_over_parts(benchmark::State& s) { render(s, "gripper_over_parts"); }

// Far out of focus: the heaviest blur (coarse raster + downsampled Gaussian path).
void BM_render_defocused(benchmark::State& state) {
  sim::WorldConfig cfg;
  cfg.specimen = "chessboard";
  sim::World w(cfg);
  (void)w.set_param("width", static_cast<double>(state.range(0)));
  (void)w.set_param("height", static_cast<double>(state.range(0)));
  (void)w.set_param("focus_step", 600);
  time_acquire(state, w);
}

// Scan step k on a 512 x 512 raster (gold on carbon, 10,000x): a stepped frame samples the
// raster, so it may cost up to, but not more than, the full frame (k = 1).
void BM_render_stepped(benchmark::State& state) {
  sim::WorldConfig cfg;
  sim::World w(cfg);
  (void)w.set_param("scan_step", static_cast<double>(state.range(0)));
  time_acquire(state, w);
}

// Gold on carbon at 512 x 512 with the fast_scan_real_detector artefacts (line offset/gain,
// jitter, hum, detector bandwidth): the cost of the artefact path over BM_render_gold_on_carbon.
void BM_render_artefacts(benchmark::State& state) {
  sim::WorldConfig cfg;
  cfg.artefacts = sim::ScanArtefacts::preset("fast_scan_real_detector");
  sim::World w(cfg);
  time_acquire(state, w);
}

}  // namespace

BENCHMARK(BM_render_artefacts)->Unit(benchmark::kMillisecond)->MeasureProcessCPUTime();
BENCHMARK(BM_render_gold_on_carbon)
    ->Arg(512)
    ->Arg(2048)
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime();
BENCHMARK(BM_render_chessboard)
    ->Arg(512)
    ->Arg(2048)
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime();
BENCHMARK(BM_render_microparts)->Arg(512)->Unit(benchmark::kMillisecond)->MeasureProcessCPUTime();
BENCHMARK(BM_render_gripper_over_parts)
    ->Arg(512)
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime();
BENCHMARK(BM_render_defocused)->Arg(512)->Unit(benchmark::kMillisecond)->MeasureProcessCPUTime();
BENCHMARK(BM_render_stepped)
    ->Arg(1)
    ->Arg(2)
    ->Arg(4)
    ->Arg(8)
    ->Arg(32)
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime();
SEMSERVO_BENCH_MAIN()
