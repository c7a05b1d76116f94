// Focus benchmarks: what autofocus adds to the loop per 512x512 frame (sharpness score plus the
// law's own update), and shape from focus per stack.
#include <vector>

#include <benchmark/benchmark.h>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "bench_common.hpp"
#include "semservo/control/autofocus.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo/vision/sharpness.hpp"

using namespace semservo;

namespace {

cv::Mat textured(int n, int seed, double blur) {
  cv::Mat f(n, n, CV_32F);
  cv::RNG rng(seed);
  rng.fill(f, cv::RNG::NORMAL, 0, 1);
  cv::GaussianBlur(f, f, cv::Size(0, 0), 2.0 + blur);
  cv::normalize(f, f, 30, 200, cv::NORM_MINMAX);
  cv::Mat out;
  f.convertTo(out, CV_8U);
  return out;
}

void BM_NormalizedVariance512(benchmark::State& st) {
  const cv::Mat im = textured(512, 1, 0);
  for (auto _ : st)
    benchmark::DoNotOptimize(vision::sharpness(im, vision::SharpnessFunction::normalized_variance));
}
BENCHMARK(BM_NormalizedVariance512)->Unit(benchmark::kMillisecond);

void BM_NormalizedVarianceRoi256(benchmark::State& st) {
  const cv::Mat im = textured(512, 1, 0);
  for (auto _ : st)
    benchmark::DoNotOptimize(vision::sharpness(im, vision::SharpnessFunction::normalized_variance,
                                               {128, 128, 256, 256}));
}
BENCHMARK(BM_NormalizedVarianceRoi256)->Unit(benchmark::kMillisecond);

/// The law's compute per observed frame, for a whole run against a synthetic Lorentzian peak.
template <class Law>
void run_law(benchmark::State& st) {
  control::AutofocusCommonOptions c;
  c.wd_mm_of_step = [](double f) { return 50.0 - 49.0 * (f - 573.0) / 645.0; };
  long frames = 0;
  for (auto _ : st) {
    Law law(c);
    const auto r = control::run_autofocus(law, [](int f, control::ScanMode) {
      return control::FocusSample{f, 2.0 + 10.0 / (1 + std::pow((f - 901.4) / 25.0, 2)), 20.0};
    });
    frames += r.frames;
  }
  st.counters["frames_per_run"] = benchmark::Counter(static_cast<double>(frames) / st.iterations());
  st.counters["law_time_per_frame"] = benchmark::Counter(
      static_cast<double>(frames), benchmark::Counter::kIsRate | benchmark::Counter::kInvert);
}
void BM_LawBracketFit(benchmark::State& st) { run_law<control::BracketFitAutofocus>(st); }
void BM_LawVisualServo(benchmark::State& st) { run_law<control::VisualServoAutofocus>(st); }
void BM_LawSearch(benchmark::State& st) { run_law<control::SearchAutofocus>(st); }
BENCHMARK(BM_LawBracketFit)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_LawVisualServo)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_LawSearch)->Unit(benchmark::kMillisecond);

void BM_LocalNormalizedVariance512(benchmark::State& st) {
  const cv::Mat im = textured(512, 2, 0);
  for (auto _ : st) benchmark::DoNotOptimize(vision::local_normalized_variance(im, 5));
}
BENCHMARK(BM_LocalNormalizedVariance512)->Unit(benchmark::kMillisecond);

void BM_ShapeFromFocusStack(benchmark::State& st) {
  const int k = static_cast<int>(st.range(0));
  std::vector<cv::Mat> stack;
  std::vector<double> wd;
  for (int i = 0; i < k; ++i) {
    stack.push_back(textured(512, 3, std::abs(i - k / 2) * 1.0));
    wd.push_back(23700 - 300.0 * i);
  }
  for (auto _ : st) benchmark::DoNotOptimize(vision::shape_from_focus(stack, wd));
}
BENCHMARK(BM_ShapeFromFocusStack)->Arg(6)->Arg(11)->Unit(benchmark::kMillisecond);

}  // namespace

SEMSERVO_BENCH_MAIN()
