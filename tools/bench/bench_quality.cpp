// Image-quality speed: SNR estimators (thesis table 3.2: median SNR at each kernel size) and
// every sharpness function (thesis table 4.2) at 512x512 and 2048x2048.
#include <benchmark/benchmark.h>

#include <cmath>
#include <string>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

namespace {

using namespace semservo::vision;

/// A gold-on-carbon-like 8- or 16-bit test image: grains on a smooth background, 1 px beam
/// blur, about 18 dB of Gaussian noise.
cv::Mat test_image(int size, int depth) {
  cv::RNG rng(1234);
  cv::Mat1f img(size, size);
  for (int y = 0; y < size; ++y)
    for (int x = 0; x < size; ++x)
      img(y, x) = float(55 + 12 * std::sin(x * 0.013) * std::cos(y * 0.011));
  for (int i = 0; i < size * size / 700; ++i) {
    const cv::Point c(rng.uniform(0, size), rng.uniform(0, size));
    const int r = rng.uniform(3, 9);
    const float level = float(rng.uniform(100.0, 130.0));
    cv::circle(img, c, r, cv::Scalar(level), cv::FILLED);
    cv::circle(img, c, r, cv::Scalar(level + 40), 1);
  }
  cv::GaussianBlur(img, img, cv::Size(), 1.0);
  cv::Mat1f noise(img.size());
  rng.fill(noise, cv::RNG::NORMAL, 0.0, 4.5);
  img += noise;
  cv::Mat out;
  img.convertTo(out, depth, depth == CV_8U ? 1.0 : 257.0);
  return out;
}

/// The 512x512 8-bit test image with per-row gain and offset noise (about a third of the noise
/// variance): the default estimator then also filters the row fit's residual.
const cv::Mat& line_noise_image() {
  static const cv::Mat img = [] {
    cv::Mat1f f;
    test_image(512, CV_8U).convertTo(f, CV_32F);
    cv::RNG rng(99);
    for (int y = 0; y < f.rows; ++y) {
      cv::Mat1f row = f.row(y);
      row = row * (1.0 + rng.gaussian(0.03)) + rng.gaussian(1.8);
    }
    cv::Mat out;
    f.convertTo(out, CV_8U);
    return out;
  }();
  return img;
}

const cv::Mat& image(int size, int depth) {
  static const cv::Mat a = test_image(512, CV_8U);
  static const cv::Mat b = test_image(2048, CV_8U);
  static const cv::Mat c = test_image(512, CV_16U);
  static const cv::Mat d = test_image(2048, CV_16U);
  if (depth == CV_8U) return size == 512 ? a : b;
  return size == 512 ? c : d;
}

// Thesis method: median filter of size k, noise = image - median, SNR from the two stds.
void BM_SnrMedian(benchmark::State& state) {
  const cv::Mat& img = image(512, CV_8U);
  SnrOptions o;
  o.method = "median";
  o.median_kernel = int(state.range(0));
  for (auto _ : state) benchmark::DoNotOptimize(estimate_snr(img, o));
  state.SetLabel("512x512 8-bit, " + std::to_string(o.median_kernel) + "x" +
                 std::to_string(o.median_kernel));
}
BENCHMARK(BM_SnrMedian)->DenseRange(3, 17, 2)->Unit(benchmark::kMillisecond);

void BM_SnrMedian16(benchmark::State& state) {
  const cv::Mat& img = image(512, CV_16U);
  SnrOptions o;
  o.method = "median";
  o.median_kernel = int(state.range(0));
  for (auto _ : state) benchmark::DoNotOptimize(estimate_snr(img, o));
  state.SetLabel("512x512 16-bit");
}
BENCHMARK(BM_SnrMedian16)->Arg(5)->Arg(7)->Unit(benchmark::kMillisecond);

// Peer: the obvious OpenCV implementation of the same method (medianBlur, float difference,
// two meanStdDev calls), to show what the fused integer version saves.
void BM_SnrMedianPeerOpenCV(benchmark::State& state) {
  const cv::Mat& img = image(512, CV_8U);
  const int k = int(state.range(0));
  for (auto _ : state) {
    cv::Mat f_hat;
    cv::medianBlur(img, f_hat, k);
    cv::Mat1f g, f;
    img.convertTo(g, CV_32F);
    f_hat.convertTo(f, CV_32F);
    cv::Scalar mu_f, sd_f, mu_n, sd_n;
    cv::meanStdDev(f, mu_f, sd_f);
    cv::meanStdDev(g - f, mu_n, sd_n);
    benchmark::DoNotOptimize(20 * std::log10(sd_f[0] / sd_n[0]));
  }
  state.SetLabel("512x512 8-bit, cv::medianBlur " + std::to_string(k) + "x" + std::to_string(k));
}
BENCHMARK(BM_SnrMedianPeerOpenCV)->Arg(5)->Unit(benchmark::kMillisecond);

void BM_SnrMethod(benchmark::State& state, std::string method, int size) {
  const cv::Mat& img = image(size, CV_8U);
  SnrOptions o;
  o.method = method;
  for (auto _ : state) benchmark::DoNotOptimize(estimate_snr(img, o));
  state.SetLabel(std::to_string(size) + "x" + std::to_string(size) + " 8-bit");
}
BENCHMARK_CAPTURE(BM_SnrMethod, highpass_512, "highpass", 512)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, highpass_white_512, "highpass_white", 512)
    ->Unit(benchmark::kMillisecond);

void BM_SnrDefaultLineNoise(benchmark::State& state) {
  const cv::Mat& img = line_noise_image();
  for (auto _ : state) benchmark::DoNotOptimize(estimate_snr(img));
  state.SetLabel("512x512 8-bit, row gain/offset noise");
}
BENCHMARK(BM_SnrDefaultLineNoise)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, highpass_slow_scan_512, "highpass_slow_scan", 512)
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, highpass_mad_512, "highpass_mad", 512)
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, immerkaer_512, "immerkaer", 512)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, acf_nn_512, "acf_nn", 512)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_SnrMethod, highpass_2048, "highpass", 2048)->Unit(benchmark::kMillisecond);

void BM_Sharpness(benchmark::State& state) {
  const auto f = all_sharpness_functions().at(std::size_t(state.range(0)));
  const int size = int(state.range(1));
  const int depth = state.range(2) == 8 ? CV_8U : CV_16U;
  const cv::Mat& img = image(size, depth);
  for (auto _ : state) benchmark::DoNotOptimize(sharpness(img, f));
  state.SetLabel(std::string(to_string(f)) + " " + std::to_string(size) + "x" +
                 std::to_string(size) + " " + std::to_string(state.range(2)) + "-bit");
}
void sharpness_args(benchmark::internal::Benchmark* b) {
  for (int i = 0; i < int(all_sharpness_functions().size()); ++i) {
    b->Args({i, 512, 8});
    b->Args({i, 2048, 8});
    b->Args({i, 512, 16});
  }
}
BENCHMARK(BM_Sharpness)->Apply(sharpness_args)->Unit(benchmark::kMicrosecond);

}  // namespace

// One OpenCV thread, so that CPU time is the whole cost of a call and the figures compare with
// the thesis' single-threaded C++.
int main(int argc, char** argv) {
  cv::setNumThreads(1);
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
