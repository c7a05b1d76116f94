// Registration speed (thesis table 3.7: phase correlation 78 ms, ORB 31 ms for 512x512) and, in
// the same run, accuracy against truth compared with OpenCV's cv::phaseCorrelate.
// Accuracy is reported as counters: rms_px over a synthetic 15-20 dB sequence with 15%
// brightness/contrast changes.
#include <benchmark/benchmark.h>

#include <cmath>
#include <map>

#include <opencv2/core/utility.hpp>
#include <opencv2/imgproc.hpp>

#include "../../tests/unit/registration/synthetic_sem.hpp"  // synthetic frames with truth
#include "semservo/vision/registration.hpp"
#include "semservo/vision/warp.hpp"

using namespace semservo::vision;

namespace {

const semservo::testing::DriftSequence& sequence(int size) {
  static std::map<int, semservo::testing::DriftSequence> cache;
  auto it = cache.find(size);
  if (it == cache.end())
    it = cache
             .emplace(size, semservo::testing::make_drift_sequence(
                                size, size > 1024 ? 4 : 9, 10.0, 15.0, 20.0,
                                2024u + static_cast<unsigned>(size)))
             .first;
  return it->second;
}

double rms(const std::vector<cv::Point2d>& est, const semservo::testing::DriftSequence& s) {
  double se = 0;
  for (size_t k = 1; k < s.frames.size(); ++k)
    se += std::pow(est[k].x - s.truth[k].x, 2) + std::pow(est[k].y - s.truth[k].y, 2);
  return std::sqrt(se / (s.frames.size() - 1));
}

// Ours, one-shot: both spectra per call (as a pairwise comparison).
void BM_PhaseCorrelation_Pair(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  PhaseCorrelator pc;
  size_t k = 1;
  for (auto _ : st) {
    benchmark::DoNotOptimize(pc.estimate(s.frames[0], s.frames[k]));
    k = k % (s.frames.size() - 1) + 1;
  }
  std::vector<cv::Point2d> est(s.frames.size());
  for (size_t i = 1; i < s.frames.size(); ++i) {
    const Registration r = pc.estimate(s.frames[0], s.frames[i]);
    est[i] = {r.dx_px, r.dy_px};
  }
  st.counters["rms_px"] = rms(est, s);
}

// Ours, per frame with the reference spectrum cached (the real-time use).
void BM_PhaseCorrelation_PerFrame(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  PhaseCorrelator pc;
  pc.set_reference(s.frames[0]);
  size_t k = 1;
  for (auto _ : st) {
    benchmark::DoNotOptimize(pc.estimate(s.frames[k]));
    k = k % (s.frames.size() - 1) + 1;
  }
  std::vector<cv::Point2d> est(s.frames.size());
  for (size_t i = 1; i < s.frames.size(); ++i) {
    const Registration r = pc.estimate(s.frames[i]);
    est[i] = {r.dx_px, r.dy_px};
  }
  st.counters["rms_px"] = rms(est, s);
}

// OpenCV's cv::phaseCorrelate with a Hann window (its documented use), same frames.
void BM_OpenCV_phaseCorrelate(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  std::vector<cv::Mat> f(s.frames.size());
  for (size_t i = 0; i < f.size(); ++i) s.frames[i].convertTo(f[i], CV_64F);
  cv::Mat hann;
  cv::createHanningWindow(hann, f[0].size(), CV_64F);
  size_t k = 1;
  for (auto _ : st) {
    // Conversion to double is part of the call's cost, as our timing includes it too.
    cv::Mat a, b;
    s.frames[0].convertTo(a, CV_64F);
    s.frames[k].convertTo(b, CV_64F);
    benchmark::DoNotOptimize(cv::phaseCorrelate(a, b, hann));
    k = k % (s.frames.size() - 1) + 1;
  }
  std::vector<cv::Point2d> est(s.frames.size());
  for (size_t i = 1; i < s.frames.size(); ++i) est[i] = cv::phaseCorrelate(f[0], f[i], hann);
  st.counters["rms_px"] = rms(est, s);
}

void keypoint_bench(benchmark::State& st, RegistrationMethod m, bool refine,
                    const char* model = "similarity", bool subpixel = true) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  RegistrationOptions o;
  o.method = m;
  o.keypoints.refine = refine;
  o.keypoints.model = model;
  o.keypoints.subpixel = subpixel;
  Registrar reg(o);
  reg.set_reference(s.frames[0]);
  size_t k = 1;
  for (auto _ : st) {
    benchmark::DoNotOptimize(reg.register_frame(s.frames[k]));
    k = k % (s.frames.size() - 1) + 1;
  }
  std::vector<cv::Point2d> est(s.frames.size());
  int refused = 0;
  for (size_t i = 1; i < s.frames.size(); ++i) {
    const Registration r = reg.register_frame(s.frames[i]);
    refused += r.ok ? 0 : 1;
    est[i] = {r.dx_px, r.dy_px};
  }
  st.counters["rms_px"] = rms(est, s);
  st.counters["refused"] = refused;
}

void BM_Orb_PerFrame(benchmark::State& st) { keypoint_bench(st, RegistrationMethod::Orb, true); }
void BM_Orb_PerFrame_NoRefine(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Orb, false);
}
// The thesis' full homography (eq. 3.23) with the sub-pixel correspondence step, then without it.
void BM_Orb_PerFrame_Homography(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Orb, true, "homography");
}
void BM_Orb_PerFrame_Homography_CornersOnly(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Orb, true, "homography", false);
}
void BM_FastBrief_PerFrame(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::FastBrief, true);
}
void BM_Akaze_PerFrame(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Akaze, true);
}
void BM_Sift_PerFrame(benchmark::State& st) { keypoint_bench(st, RegistrationMethod::Sift, true); }
void BM_LogPolar_PerFrame(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::LogPolar, true);
}
void BM_Consensus_PerFrame(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Consensus, true);
}
// The default method through the engine: phase correlation behind its rotation guard (the
// log-polar spectrum of each frame), against BM_PhaseCorrelation_PerFrame without it.
void BM_Registrar_Phase_PerFrame(benchmark::State& st) {
  keypoint_bench(st, RegistrationMethod::Phase, true);
}

// ORB both images per call (no cached reference), the thesis' pairwise setting.
void BM_Orb_Pair(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  RegistrationOptions o;
  o.method = RegistrationMethod::Orb;
  for (auto _ : st) benchmark::DoNotOptimize(register_images(s.frames[0], s.frames[1], o));
}

void BM_CorrectionWarp_Translation(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  const cv::Matx33d H(1, 0, 3.37, 0, 1, -2.21, 0, 0, 1);
  for (auto _ : st) benchmark::DoNotOptimize(correct_drift(s.frames[1], H));
}

void BM_CorrectionWarp_Homography(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  const cv::Matx33d H(1.0003, 0.0006, 3.37, 0.0001, 1.0007, -2.21, 1e-7, -2e-7, 1);
  for (auto _ : st) benchmark::DoNotOptimize(correct_drift(s.frames[1], H));
}

}  // namespace

BENCHMARK(BM_PhaseCorrelation_PerFrame)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_PhaseCorrelation_Pair)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_OpenCV_phaseCorrelate)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Orb_PerFrame)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Orb_PerFrame_NoRefine)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Orb_PerFrame_Homography)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Orb_PerFrame_Homography_CornersOnly)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Orb_Pair)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_FastBrief_PerFrame)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Akaze_PerFrame)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Sift_PerFrame)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_LogPolar_PerFrame)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Registrar_Phase_PerFrame)->Arg(256)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Consensus_PerFrame)->Arg(512)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_CorrectionWarp_Translation)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_CorrectionWarp_Homography)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
int main(int argc, char** argv) {
  cv::setNumThreads(1);  // CPU time below is the benchmark thread's: keep OpenCV on it
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
