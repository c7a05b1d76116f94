// External scan generator cost on one core: the X/Y waveform of every block plus the reduction
// of the detector samples to pixels, as the external-scan backend runs them beside a DAQ. The
// issue's budget: 512 x 512 at 4x oversampling in <= 5 ms CPU, and a 2 MS/s DAQ kept up with
// at most half a core (>= 4 MS/s on one core).
#include <benchmark/benchmark.h>

#include <ctime>
#include <memory>
#include <random>
#include <vector>

#include "bench_common.hpp"
#include "semservo/scan/scan_plan.hpp"

using namespace semservo;

namespace {

double thread_cpu_s() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + ts.tv_nsec * 1e-9;
}

/// One frame: waveform(b) then accumulate(b) for every block of every pass, then finish().
/// Args: size (square), oversampling, AO samples per block (0: the plan's default cap),
/// serpentine.
void scan_frame(benchmark::State& state) {
  scan::ScanSettings s;
  s.area.width = s.area.height = static_cast<int>(state.range(0));
  s.oversampling = static_cast<int>(state.range(1));
  s.dwell_ns = 500.0 * s.oversampling;  // a 2 MS/s AI
  s.settle_ns = 20000;                  // 40 samples of flyback per line at 2 MS/s
  s.frame_settle_ns = 100000;
  s.rotation_deg = 12.5;
  s.serpentine = state.range(3) != 0;
  scan::DaqTiming daq;
  if (state.range(2) > 0) daq.max_block_samples = static_cast<std::size_t>(state.range(2));
  auto made =
      scan::ScanPlan::make(s, scan::FieldVolts{}, {scan::SafeRange{}, scan::SafeRange{}}, daq);
  if (!made) {
    state.SkipWithError(made.error().message().c_str());
    return;
  }
  const auto plan = std::make_unique<scan::ScanPlan>(*made);
  std::size_t most = 0;
  for (int b = 0; b < plan->blocks(); ++b) most = std::max(most, plan->block_ao_samples(b));
  std::vector<float> xy(2 * most), ai(most * static_cast<std::size_t>(s.oversampling));
  std::mt19937 rng(1);
  std::normal_distribution<float> noise(0.5f, 0.2f);
  for (float& v : ai) v = noise(rng);  // a detector's noisy video, reused every block
  scan::PixelReducer reducer(*plan, -1, 1);

  double cpu_s = 0;
  for (auto _ : state) {
    const double c0 = thread_cpu_s();
    reducer.begin_frame();
    for (int pass = 0; pass < s.frame_repeat; ++pass)
      for (int b = 0; b < plan->blocks(); ++b) {
        const std::size_t n = plan->block_ao_samples(b);
        plan->waveform(b, std::span<float>(xy.data(), 2 * n));
        benchmark::ClobberMemory();  // the DAQ reads the waveform
        reducer.accumulate(pass, b, std::span<const float>(ai.data(), n * s.oversampling));
      }
    benchmark::DoNotOptimize(reducer.finish());
    cpu_s += thread_cpu_s() - c0;
  }
  const double it = static_cast<double>(state.iterations());
  const double ao = static_cast<double>(plan->total_ao_samples());
  const double ai_n = ao * s.oversampling;
  state.counters["cpu_ms"] = cpu_s / it * 1e3;
  state.counters["blocks"] = plan->blocks();
  state.counters["ai_MS_per_s"] = ai_n * it / cpu_s * 1e-6;  // detector samples per CPU second
  state.counters["ao_MS_per_s"] = ao * it / cpu_s * 1e-6;    // waveform samples per CPU second
  // The share of one core this work takes beside a DAQ whose AI runs at 2 MS/s.
  state.counters["core_at_2MSs"] = 2e6 / (ai_n * it / cpu_s);
}

/// The plan itself (validation, geometry, safe-range bound): once per frame or setting change.
void plan_make(benchmark::State& state) {
  scan::ScanSettings s;
  s.area.width = s.area.height = 16384;
  s.rotation_deg = 3;
  for (auto _ : state)
    benchmark::DoNotOptimize(scan::ScanPlan::make(
        s, scan::FieldVolts{}, {scan::SafeRange{}, scan::SafeRange{}}, scan::DaqTiming{}));
}

}  // namespace

// size, oversampling, block cap (0: default 4 Mi samples), serpentine
BENCHMARK(scan_frame)
    ->Name("BM_scan_frame")
    ->Args({512, 4, 0, 0})
    ->Args({512, 4, 65536, 1})
    ->Args({512, 1, 0, 0})
    ->Args({2048, 4, 1 << 20, 0})
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime();
BENCHMARK(plan_make)->Name("BM_scan_plan_make")->Unit(benchmark::kMicrosecond);
SEMSERVO_BENCH_MAIN()
