#pragma once
// What every benchmark program shares: OpenCV pinned to one thread, clocks (wall, thread CPU,
// process CPU), the side-by-side timing of semservo and its peer on the same input, and a main
// that exits non-zero when any row (a peer row above all) could not be measured.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <exception>
#include <string>
#include <vector>

#include <unistd.h>

#include <opencv2/core/utility.hpp>

namespace semservo::bench {

inline double clock_s(clockid_t id) {
  timespec ts{};
  clock_gettime(id, &ts);
  return static_cast<double>(ts.tv_sec) + static_cast<double>(ts.tv_nsec) * 1e-9;
}
/// CPU time of the calling thread (the benchmark thread; OpenCV is pinned to it).
inline double thread_cpu_s() { return clock_s(CLOCK_THREAD_CPUTIME_ID); }
/// CPU time of the whole process (every thread a call may start).
inline double process_cpu_s() { return clock_s(CLOCK_PROCESS_CPUTIME_ID); }
inline double wall_s() { return clock_s(CLOCK_MONOTONIC); }

/// Whether this is the test suite's smoke run (SEMSERVO_BENCH_SMOKE set): a benchmark with a
/// fixed iteration count runs only a few, to show it works, not how fast.
inline bool smoke() { return std::getenv("SEMSERVO_BENCH_SMOKE") != nullptr; }
/// n iterations, or at most `few` in a smoke run.
inline benchmark::IterationCount iterations(benchmark::IterationCount n,
                                            benchmark::IterationCount few = 5) {
  return smoke() ? std::min(n, few) : n;
}

/// Root mean square of values (NaN when empty, so an accuracy that was not measured fails).
inline double rms(const std::vector<double>& v) {
  if (v.empty()) return std::nan("");
  double s = 0;
  for (double x : v) s += x * x;
  return std::sqrt(s / static_cast<double>(v.size()));
}

/// Times `ours` and `peer` alternately, one call each per benchmark iteration, on the same
/// input: thread CPU and wall time of each, as counters ours_cpu_ms, peer_cpu_ms, ours_wall_ms,
/// peer_wall_ms and the ratios peer/ours (ratio_cpu, ratio_wall: > 1 = semservo faster). Each
/// callable takes the iteration index and returns false when it produced no result; that, or an
/// exception, ends the row with an error (the program then exits non-zero). Returns whether
/// both were measured. SEMSERVO_BENCH_BREAK_PEER=1 makes every peer return nothing, so the test
/// suite can check that a program whose peer row fails exits non-zero.
template <class Ours, class Peer>
bool compare(benchmark::State& st, Ours&& ours, Peer&& peer) {
  const bool break_peer = std::getenv("SEMSERVO_BENCH_BREAK_PEER") != nullptr;
  double oc = 0, ow = 0, pc = 0, pw = 0;
  std::size_t k = 0;
  try {
    for (auto _ : st) {
      double c0 = thread_cpu_s(), w0 = wall_s();
      const bool a = ours(k);
      oc += thread_cpu_s() - c0;
      ow += wall_s() - w0;
      c0 = thread_cpu_s();
      w0 = wall_s();
      const bool b = peer(k) && !break_peer;
      pc += thread_cpu_s() - c0;
      pw += wall_s() - w0;
      ++k;
      if (!a || !b) {
        st.SkipWithError(a ? "the peer returned no result" : "semservo returned no result");
        return false;
      }
    }
  } catch (const std::exception& e) {
    st.SkipWithError((std::string("threw: ") + e.what()).c_str());
    return false;
  }
  const double n = static_cast<double>(k == 0 ? 1 : k);
  st.counters["ours_cpu_ms"] = oc / n * 1e3;
  st.counters["peer_cpu_ms"] = pc / n * 1e3;
  st.counters["ours_wall_ms"] = ow / n * 1e3;
  st.counters["peer_wall_ms"] = pw / n * 1e3;
  st.counters["ratio_cpu"] = oc > 0 ? pc / oc : 0.0;
  st.counters["ratio_wall"] = ow > 0 ? pw / ow : 0.0;
  return true;
}

/// Records the accuracy of both on the same frames (ours_err, peer_err; the unit is in the
/// row's label). A value that is not finite means the accuracy could not be measured: the row
/// fails.
inline void accuracy(benchmark::State& st, double ours_err, double peer_err) {
  if (!std::isfinite(ours_err) || !std::isfinite(peer_err)) {
    st.SkipWithError(std::isfinite(ours_err) ? "the peer's accuracy could not be measured"
                                             : "semservo's accuracy could not be measured");
    return;
  }
  st.counters["ours_err"] = ours_err;
  st.counters["peer_err"] = peer_err;
}

/// The console reporter, counting the rows that ended with an error.
class CountingReporter final : public benchmark::ConsoleReporter {
 public:
  CountingReporter() : ConsoleReporter(isatty(STDOUT_FILENO) ? OO_ColorTabular : OO_Tabular) {}
  int errors = 0;
  void ReportRuns(const std::vector<Run>& runs) override {
    for (const auto& r : runs)
      if (r.error_occurred) ++errors;
    ConsoleReporter::ReportRuns(runs);
  }
};

/// main() of every benchmark program: OpenCV on one thread (CPU time is then the single-core
/// cost, and a peer gets no threads semservo does not get), exit 1 when a row failed.
inline int run_main(int argc, char** argv) {
  cv::setNumThreads(1);
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  CountingReporter console;
  benchmark::RunSpecifiedBenchmarks(&console);
  benchmark::Shutdown();
  if (console.errors > 0) {
    std::fprintf(stderr, "%d benchmark row(s) could not be measured\n", console.errors);
    return 1;
  }
  return 0;
}

}  // namespace semservo::bench

#define SEMSERVO_BENCH_MAIN() \
  int main(int argc, char** argv) { return semservo::bench::run_main(argc, argv); }
