// Image-quality speed: SNR estimators (thesis table 3.2: median SNR at each kernel size) and
// every sharpness function (thesis table 4.2) at 512x512 and 2048x2048; beside them, in the same
// run and on the same frames, the OpenCV peers (BM_Peer_*): the thesis' medianBlur + meanStdDev
// SNR, and the OpenCV one-liners for sharpness, with their accuracy.
#include <benchmark/benchmark.h>

#include <cmath>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "bench_common.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

namespace {

using namespace semservo::vision;

/// The noise-free scene of test_image(): grains on a smooth background, 1 px beam blur (float,
/// 8-bit grey levels).
cv::Mat1f clean_image(int size) {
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
  return img;
}

/// clean_image() plus Gaussian noise of sigma grey levels (seeded), as 8- or 16-bit.
cv::Mat noisy_image(const cv::Mat1f& clean, double sigma, int depth, std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat1f noise(clean.size());
  rng.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  cv::Mat1f img = clean + noise;
  cv::Mat out;
  img.convertTo(out, depth, depth == CV_8U ? 1.0 : 257.0);
  return out;
}

/// A gold-on-carbon-like 8- or 16-bit test image, about 18 dB of Gaussian noise.
cv::Mat test_image(int size, int depth) { return noisy_image(clean_image(size), 4.5, depth, 1234); }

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

/// Frames with a known SNR: the clean scene plus noise of sigma 2, 3, 4.5, 6.5 and 9 grey levels;
/// truth = 20 log10(std(clean) / sigma) dB.
struct SnrFrames {
  std::vector<cv::Mat> frames;
  std::vector<double> truth_db;
};
const SnrFrames& snr_frames() {
  static const SnrFrames s = [] {
    SnrFrames out;
    const cv::Mat1f clean = clean_image(512);
    cv::Scalar mu, sd;
    cv::meanStdDev(clean, mu, sd);
    std::uint64_t seed = 7;
    for (double sigma : {2.0, 3.0, 4.5, 6.5, 9.0}) {
      out.frames.push_back(noisy_image(clean, sigma, CV_8U, seed++));
      out.truth_db.push_back(20 * std::log10(sd[0] / sigma));
    }
    return out;
  }();
  return s;
}

/// The thesis' median method written with OpenCV: medianBlur, float difference, two meanStdDev.
double snr_peer_opencv(const cv::Mat& img, int k) {
  cv::Mat f_hat;
  cv::medianBlur(img, f_hat, k);
  cv::Mat1f g, f;
  img.convertTo(g, CV_32F);
  f_hat.convertTo(f, CV_32F);
  cv::Scalar mu_f, sd_f, mu_n, sd_n;
  cv::meanStdDev(f, mu_f, sd_f);
  cv::meanStdDev(g - f, mu_n, sd_n);
  return 20 * std::log10(sd_f[0] / sd_n[0]);
}

// Peer row: semservo's median SNR against the OpenCV version of the same method, both on the
// same five frames of known SNR; accuracy = RMS error against the truth in dB.
void BM_Peer_SnrMedian(benchmark::State& state) {
  const SnrFrames& s = snr_frames();
  const int k = int(state.range(0));
  SnrOptions o;
  o.method = "median";
  o.median_kernel = k;
  const std::size_t n = s.frames.size();
  const bool ok = semservo::bench::compare(
      state, [&](std::size_t i) { return std::isfinite(estimate_snr(s.frames[i % n], o).snr_db); },
      [&](std::size_t i) { return std::isfinite(snr_peer_opencv(s.frames[i % n], k)); });
  if (!ok) return;
  std::vector<double> ours, peer;
  for (std::size_t i = 0; i < n; ++i) {
    ours.push_back(estimate_snr(s.frames[i], o).snr_db - s.truth_db[i]);
    peer.push_back(snr_peer_opencv(s.frames[i], k) - s.truth_db[i]);
  }
  semservo::bench::accuracy(state, semservo::bench::rms(ours), semservo::bench::rms(peer));
  state.SetLabel("SNR median " + std::to_string(k) + "x" + std::to_string(k) +
                 " 512x512 8-bit|cv::medianBlur + 2x cv::meanStdDev (thesis method)|dB RMS vs "
                 "truth");
}
BENCHMARK(BM_Peer_SnrMedian)->Arg(3)->Arg(5)->Unit(benchmark::kMillisecond);

// Peer row, default estimator: semservo's default SNR (high-pass) against the same OpenCV
// medianBlur + meanStdDev 5x5, on the same frames.
void BM_Peer_SnrDefault(benchmark::State& state) {
  const SnrFrames& s = snr_frames();
  const std::size_t n = s.frames.size();
  const bool ok = semservo::bench::compare(
      state, [&](std::size_t i) { return std::isfinite(estimate_snr(s.frames[i % n]).snr_db); },
      [&](std::size_t i) { return std::isfinite(snr_peer_opencv(s.frames[i % n], 5)); });
  if (!ok) return;
  std::vector<double> ours, peer;
  for (std::size_t i = 0; i < n; ++i) {
    ours.push_back(estimate_snr(s.frames[i]).snr_db - s.truth_db[i]);
    peer.push_back(snr_peer_opencv(s.frames[i], 5) - s.truth_db[i]);
  }
  semservo::bench::accuracy(state, semservo::bench::rms(ours), semservo::bench::rms(peer));
  state.SetLabel(
      "SNR default (highpass) 512x512 8-bit|cv::medianBlur 5 + 2x cv::meanStdDev|dB RMS vs truth");
}
BENCHMARK(BM_Peer_SnrDefault)->Unit(benchmark::kMillisecond);

/// The OpenCV one-liners for sharpness.
double cv_laplacian_variance(const cv::Mat& img) {
  cv::Mat lap;
  cv::Laplacian(img, lap, CV_32F);
  cv::Scalar mu, sd;
  cv::meanStdDev(lap, mu, sd);
  return sd[0] * sd[0];
}
double cv_sobel_energy(const cv::Mat& img) {
  cv::Mat gx, gy;
  cv::Sobel(img, gx, CV_32F, 1, 0);
  cv::Sobel(img, gy, CV_32F, 0, 1);
  return cv::sum(gx.mul(gx) + gy.mul(gy))[0] / static_cast<double>(img.total());
}
double cv_normalized_variance(const cv::Mat& img) {
  cv::Scalar mu, sd;
  cv::meanStdDev(img, mu, sd);
  return sd[0] * sd[0] / mu[0];
}
double cv_variance(const cv::Mat& img) {
  cv::Scalar mu, sd;
  cv::meanStdDev(img, mu, sd);
  return sd[0] * sd[0];
}

/// A focus series of the 512x512 scene: Gaussian blur sigma 0.3 + 0.7 |k - 4| px, noise 4.5 grey
/// levels; frame 4 is in focus.
const std::vector<cv::Mat>& focus_series() {
  static const std::vector<cv::Mat> s = [] {
    std::vector<cv::Mat> out;
    const cv::Mat1f clean = clean_image(512);
    for (int k = 0; k < 9; ++k) {
      cv::Mat1f b;
      cv::GaussianBlur(clean, b, cv::Size(), 0.3 + 0.7 * std::abs(k - 4));
      out.push_back(noisy_image(b, 4.5, CV_8U, 50 + static_cast<std::uint64_t>(k)));
    }
    return out;
  }();
  return s;
}

/// Frames between the focus series' best score and the in-focus frame (4).
template <class F>
double focus_peak_error(F&& score) {
  const auto& s = focus_series();
  std::size_t best = 0;
  double best_v = -1e300;
  for (std::size_t k = 0; k < s.size(); ++k) {
    const double v = score(s[k]);
    if (!std::isfinite(v)) return std::nan("");
    if (v > best_v) best_v = v, best = k;
  }
  return std::abs(static_cast<double>(best) - 4.0);
}

// Peer rows for sharpness: semservo's function against the OpenCV one-liner nearest to it, on
// the focus series (each iteration one frame of it); accuracy = frames between the series'
// highest score and the in-focus frame.
void peer_sharpness(benchmark::State& state, SharpnessFunction f, double (*peer)(const cv::Mat&),
                    const char* peer_name) {
  const auto& s = focus_series();
  const bool ok = semservo::bench::compare(
      state, [&](std::size_t i) { return std::isfinite(sharpness(s[i % s.size()], f)); },
      [&](std::size_t i) { return std::isfinite(peer(s[i % s.size()])); });
  if (!ok) return;
  semservo::bench::accuracy(state,
                            focus_peak_error([&](const cv::Mat& m) { return sharpness(m, f); }),
                            focus_peak_error(peer));
  state.SetLabel(std::string(to_string(f)) + " 512x512 8-bit|" + peer_name +
                 "|focus peak error, frames");
}
void BM_Peer_Sharpness_NormalizedVariance(benchmark::State& s) {
  peer_sharpness(s, SharpnessFunction::normalized_variance, cv_normalized_variance,
                 "cv::meanStdDev, var/mean");
}
void BM_Peer_Sharpness_Variance(benchmark::State& s) {
  peer_sharpness(s, SharpnessFunction::variance, cv_variance, "cv::meanStdDev, var");
}
void BM_Peer_Sharpness_Tenengrad(benchmark::State& s) {
  peer_sharpness(s, SharpnessFunction::tenengrad, cv_sobel_energy, "cv::Sobel x2, mean(gx^2+gy^2)");
}
void BM_Peer_Sharpness_ModifiedLaplacian(benchmark::State& s) {
  peer_sharpness(s, SharpnessFunction::modified_laplacian, cv_laplacian_variance,
                 "cv::Laplacian + cv::meanStdDev (Laplacian variance)");
}
void BM_Peer_Sharpness_SquaredGradient(benchmark::State& s) {
  peer_sharpness(s, SharpnessFunction::squared_gradient, cv_sobel_energy,
                 "cv::Sobel x2, mean(gx^2+gy^2)");
}
BENCHMARK(BM_Peer_Sharpness_NormalizedVariance)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Peer_Sharpness_Variance)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Peer_Sharpness_Tenengrad)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Peer_Sharpness_ModifiedLaplacian)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_Peer_Sharpness_SquaredGradient)->Unit(benchmark::kMicrosecond);

}  // namespace

SEMSERVO_BENCH_MAIN()
