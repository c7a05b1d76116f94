// Every per-frame kernel at 512^2, 1024^2, 2048^2 and 4096^2 (8-bit): SNR (default estimator and
// the thesis' median method, beside a medianBlur-based peer), each sharpness function, phase
// correlation (beside OpenCV's phaseCorrelate), ORB homography, the correction warp, the
// photometric feature with its interaction matrix and one Levenberg-Marquardt step, and shape
// from focus per 11-image stack (512 and 1024). One call per iteration on a textured, noisy image.
// OpenCV runs single-threaded (bench_common.hpp) so the CPU column is the single-core cost.
#include <benchmark/benchmark.h>

#include <cmath>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "bench_common.hpp"
#include "semservo/control/servo.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo/vision/warp.hpp"

namespace {
using namespace semservo;

/// A blob-and-grain texture with Gaussian noise (about 15 dB), shifted by (dx, dy) px.
cv::Mat texture(int n, double dx = 0, double dy = 0, double blur = 0, std::uint64_t seed = 1) {
  cv::Mat base(n, n, CV_32F);
  cv::RNG rng(seed);
  rng.fill(base, cv::RNG::UNIFORM, 0.0, 1.0);
  cv::GaussianBlur(base, base, cv::Size(0, 0), 3.0);
  cv::normalize(base, base, 30, 220, cv::NORM_MINMAX);
  if (dx != 0 || dy != 0) {
    cv::Mat M = (cv::Mat_<double>(2, 3) << 1, 0, dx, 0, 1, dy);
    cv::warpAffine(base, base, M, base.size(), cv::INTER_LINEAR, cv::BORDER_REFLECT);
  }
  if (blur > 0) cv::GaussianBlur(base, base, cv::Size(0, 0), blur);
  cv::Mat noise(n, n, CV_32F);
  cv::RNG nrng(seed + 99);
  nrng.fill(noise, cv::RNG::NORMAL, 0.0, 8.0);
  cv::Mat sum = base + noise, out;
  sum.convertTo(out, CV_8U);
  return out;
}

void sizes(benchmark::internal::Benchmark* b) {
  for (int n : {512, 1024, 2048, 4096}) b->Arg(n);
  b->Unit(benchmark::kMillisecond);
}

void BM_Snr_Default(benchmark::State& s) {
  const auto img = texture(static_cast<int>(s.range(0)));
  for (auto _ : s) benchmark::DoNotOptimize(vision::estimate_snr(img));
}
BENCHMARK(BM_Snr_Default)->Apply(sizes);

void BM_Snr_Median5(benchmark::State& s) {
  const auto img = texture(static_cast<int>(s.range(0)));
  vision::SnrOptions o;
  o.method = "median";
  o.median_kernel = 5;
  for (auto _ : s) benchmark::DoNotOptimize(vision::estimate_snr(img, o));
}
BENCHMARK(BM_Snr_Median5)->Apply(sizes);

/// Peer: the plain OpenCV version of the median method (medianBlur, difference, two std devs).
void BM_Snr_PeerOpenCVMedianBlur5(benchmark::State& s) {
  const auto img = texture(static_cast<int>(s.range(0)));
  for (auto _ : s) {
    cv::Mat med, diff;
    cv::medianBlur(img, med, 5);
    cv::subtract(img, med, diff, cv::noArray(), CV_32F);
    cv::Scalar m1, sd_noise, m2, sd_signal;
    cv::meanStdDev(diff, m1, sd_noise);
    cv::meanStdDev(med, m2, sd_signal);
    benchmark::DoNotOptimize(20.0 * std::log10(sd_signal[0] / std::max(1e-9, sd_noise[0])));
  }
}
BENCHMARK(BM_Snr_PeerOpenCVMedianBlur5)->Apply(sizes);

void BM_Sharpness(benchmark::State& s) {
  const auto f = vision::all_sharpness_functions().at(static_cast<std::size_t>(s.range(0)));
  const auto img = texture(static_cast<int>(s.range(1)));
  s.SetLabel(std::string(vision::to_string(f)));
  for (auto _ : s) benchmark::DoNotOptimize(vision::sharpness(img, f));
}
void sharpness_args(benchmark::internal::Benchmark* b) {
  for (std::size_t i = 0; i < vision::all_sharpness_functions().size(); ++i)
    for (int n : {512, 1024, 2048, 4096}) b->Args({static_cast<long>(i), n});
  b->Unit(benchmark::kMillisecond);
}
BENCHMARK(BM_Sharpness)->Apply(sharpness_args);

/// Phase correlation per frame with a fixed reference (the engine keeps its spectrum).
void BM_PhaseCorrelation(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  const auto ref = texture(n), cur = texture(n, 3.4, -2.7);
  vision::Registrar r;
  r.set_reference(ref);
  for (auto _ : s) benchmark::DoNotOptimize(r.register_frame(cur));
}
BENCHMARK(BM_PhaseCorrelation)->Apply(sizes);

void BM_PhaseCorrelation_PeerOpenCV(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  cv::Mat ref, cur;
  texture(n).convertTo(ref, CV_32F);
  texture(n, 3.4, -2.7).convertTo(cur, CV_32F);
  cv::Mat window;
  cv::createHanningWindow(window, ref.size(), CV_32F);
  for (auto _ : s) benchmark::DoNotOptimize(cv::phaseCorrelate(ref, cur, window));
}
BENCHMARK(BM_PhaseCorrelation_PeerOpenCV)->Apply(sizes);

void BM_OrbHomography(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  const auto ref = texture(n), cur = texture(n, 3.4, -2.7);
  vision::RegistrationOptions o;
  o.method = vision::RegistrationMethod::Orb;
  vision::Registrar r(o);
  r.set_reference(ref);
  for (auto _ : s) benchmark::DoNotOptimize(r.register_frame(cur));
}
BENCHMARK(BM_OrbHomography)->Apply(sizes);

void BM_Warp(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  const auto cur = texture(n, 3.4, -2.7);
  const cv::Matx33d H(0.9999, -0.0087, 3.4, 0.0087, 0.9999, -2.7, 0, 0, 1);
  for (auto _ : s) benchmark::DoNotOptimize(vision::correct_drift(cur, H));
}
BENCHMARK(BM_Warp)->Apply(sizes);

/// The photometric feature s = I with its gradient (the interaction matrix L_I = -grad(I) J is
/// this gradient times the 2x2 calibration), at the finest level.
void BM_PhotometricInteractionMatrix(benchmark::State& s) {
  const auto img = texture(static_cast<int>(s.range(0)));
  for (auto _ : s)
    benchmark::DoNotOptimize(control::PhotometricFeature::from_image(img, 24, 1.0, true));
}
BENCHMARK(BM_PhotometricInteractionMatrix)->Apply(sizes);

/// One Levenberg-Marquardt step at the finest level (single-level servo).
void BM_PhotometricLmStep(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  const auto desired = texture(n), current = texture(n, 1.2, -0.8);
  control::StageImageCalibration cal;
  control::PhotometricOptions o;
  o.blur_sigmas_px = {1.0};
  control::PhotometricServo servo(desired, cal, o);
  for (auto _ : s) benchmark::DoNotOptimize(servo.step(current));
}
BENCHMARK(BM_PhotometricLmStep)->Apply(sizes);

/// Shape from focus on an 11-image focus stack (blur 4 px .. 0 .. 4 px), surface fit included.
void BM_ShapeFromFocusStack11(benchmark::State& s) {
  const int n = static_cast<int>(s.range(0));
  std::vector<cv::Mat> stack;
  std::vector<double> wd;
  for (int k = 0; k < 11; ++k) {
    stack.push_back(texture(n, 0, 0, 0.2 + 0.8 * std::abs(k - 5), 7));
    wd.push_back(10000.0 + 5.0 * k);
  }
  for (auto _ : s) benchmark::DoNotOptimize(vision::shape_from_focus(stack, wd));
}
// 512 and 1024 only: one 4096 stack takes minutes of CPU, beyond the run's budget.
BENCHMARK(BM_ShapeFromFocusStack11)
    ->Arg(512)
    ->Arg(1024)
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1);

}  // namespace

SEMSERVO_BENCH_MAIN()
