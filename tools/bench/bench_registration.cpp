// Registration speed (thesis table 3.7: phase correlation 78 ms, ORB 31 ms for 512x512) and, in
// the same run, accuracy against truth. Accuracy is reported as counters: rms_px over a
// synthetic 15-20 dB sequence with 15% brightness/contrast changes. BM_Peer_* rows time
// semservo and its OpenCV peer alternately on the same frames (bench_common.hpp): phase
// correlation against cv::phaseCorrelate with and without a Hann window, the ORB homography
// against the thesis' OpenCV ORB + BFMatcher + findHomography, the warp against
// cv::warpPerspective.
#include <benchmark/benchmark.h>

#include <cmath>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>

#include "../../tests/unit/registration/synthetic_sem.hpp"  // synthetic frames with truth
#include "bench_common.hpp"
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

// ---- Peer rows: semservo and OpenCV alternately on the same frames ----

/// The translation truth of frame k as a homography (reference px -> current px).
cv::Matx33d truth_h(const semservo::testing::DriftSequence& s, std::size_t k) {
  return {1, 0, s.truth[k].x, 0, 1, s.truth[k].y, 0, 0, 1};
}

/// RMS over the four frame corners of |H c - H_true c| (px): the homography corner error.
double corner_error(const cv::Matx33d& H, const cv::Matx33d& T, cv::Size size) {
  std::vector<double> e;
  for (const cv::Point2d c :
       {cv::Point2d(0, 0), cv::Point2d(size.width - 1, 0), cv::Point2d(0, size.height - 1),
        cv::Point2d(size.width - 1, size.height - 1)}) {
    const cv::Vec3d a = H * cv::Vec3d(c.x, c.y, 1), b = T * cv::Vec3d(c.x, c.y, 1);
    e.push_back(std::hypot(a[0] / a[2] - b[0] / b[2], a[1] / a[2] - b[1] / b[2]));
  }
  return semservo::bench::rms(e);
}

/// cv::phaseCorrelate on frames converted to double, reference converted once (as ours keeps
/// its spectrum), with or without a Hann window.
struct CvPhase {
  cv::Mat ref, window;
  CvPhase(const cv::Mat& reference, bool hann) {
    reference.convertTo(ref, CV_64F);
    if (hann) cv::createHanningWindow(window, ref.size(), CV_64F);
  }
  cv::Point2d operator()(const cv::Mat& frame) const {
    cv::Mat cur;
    frame.convertTo(cur, CV_64F);
    return cv::phaseCorrelate(ref, cur, window);
  }
};

// semservo's phase correlation per frame (reference spectrum cached) against cv::phaseCorrelate;
// accuracy = shift RMS error against the known shift, px.
void BM_Peer_PhaseCorrelation(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  const bool hann = st.range(1) != 0;
  PhaseCorrelator pc;
  pc.set_reference(s.frames[0]);
  const CvPhase peer(s.frames[0], hann);
  const std::size_t n = s.frames.size() - 1;
  const bool ok = semservo::bench::compare(
      st, [&](std::size_t i) { return pc.estimate(s.frames[1 + i % n]).ok; },
      [&](std::size_t i) {
        const cv::Point2d d = peer(s.frames[1 + i % n]);
        return std::isfinite(d.x) && std::isfinite(d.y);
      });
  if (!ok) return;
  std::vector<double> ours, theirs;
  for (std::size_t k = 1; k <= n; ++k) {
    const Registration r = pc.estimate(s.frames[k]);
    ours.push_back(r.ok ? std::hypot(r.dx_px - s.truth[k].x, r.dy_px - s.truth[k].y)
                        : std::nan(""));
    const cv::Point2d d = peer(s.frames[k]);
    theirs.push_back(std::hypot(d.x - s.truth[k].x, d.y - s.truth[k].y));
  }
  semservo::bench::accuracy(st, semservo::bench::rms(ours), semservo::bench::rms(theirs));
  const std::string sz = std::to_string(st.range(0));
  st.SetLabel("phase correlation per frame " + sz + "x" + sz + "|cv::phaseCorrelate" +
              (hann ? " + cv::createHanningWindow" : ", no window") + "|shift RMS px vs truth");
}

/// The thesis' OpenCV keypoint pipeline: ORB (500 features) on both images, brute-force Hamming
/// matching with cross-check, findHomography with RANSAC (3 px). With a cached reference, the
/// reference's keypoints and descriptors are computed once.
class CvOrbHomography {
 public:
  CvOrbHomography(const cv::Mat& reference, bool cache) : cache_(cache), ref_(reference) {
    if (cache_) orb_->detectAndCompute(ref_, cv::noArray(), kr_, dr_);
  }
  /// Empty when no homography was found.
  cv::Mat operator()(const cv::Mat& frame) {
    std::vector<cv::KeyPoint> kr, kc;
    cv::Mat dr, dc;
    if (cache_) {
      kr = kr_;
      dr = dr_;
    } else {
      orb_->detectAndCompute(ref_, cv::noArray(), kr, dr);
    }
    orb_->detectAndCompute(frame, cv::noArray(), kc, dc);
    if (dr.empty() || dc.empty()) return {};
    std::vector<cv::DMatch> m;
    matcher_.match(dr, dc, m);
    if (m.size() < 4) return {};
    std::vector<cv::Point2f> a, b;
    for (const auto& x : m) {
      a.push_back(kr[static_cast<std::size_t>(x.queryIdx)].pt);
      b.push_back(kc[static_cast<std::size_t>(x.trainIdx)].pt);
    }
    return cv::findHomography(a, b, cv::RANSAC, 3.0);
  }

 private:
  bool cache_;
  cv::Mat ref_;
  cv::Ptr<cv::ORB> orb_ = cv::ORB::create(500);
  cv::BFMatcher matcher_{cv::NORM_HAMMING, true};
  std::vector<cv::KeyPoint> kr_;
  cv::Mat dr_;
};

// semservo's ORB homography per frame (reference cached) against the thesis' OpenCV pipeline,
// pairwise as the thesis ran it (range(1) = 0) or with the reference's keypoints cached too
// (range(1) = 1); accuracy = homography corner error RMS against the known shift, px.
void BM_Peer_OrbHomography(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  const bool cache = st.range(1) != 0;
  RegistrationOptions o;
  o.method = RegistrationMethod::Orb;
  o.keypoints.model = "homography";
  Registrar reg(o);
  reg.set_reference(s.frames[0]);
  CvOrbHomography peer(s.frames[0], cache);
  const std::size_t n = s.frames.size() - 1;
  const bool ok = semservo::bench::compare(
      st, [&](std::size_t i) { return reg.register_frame(s.frames[1 + i % n]).ok; },
      [&](std::size_t i) { return !peer(s.frames[1 + i % n]).empty(); });
  if (!ok) return;
  std::vector<double> ours, theirs;
  for (std::size_t k = 1; k <= n; ++k) {
    const Registration r = reg.register_frame(s.frames[k]);
    ours.push_back(r.ok ? corner_error(r.H, truth_h(s, k), s.frames[0].size()) : std::nan(""));
    const cv::Mat H = peer(s.frames[k]);
    theirs.push_back(H.empty() ? std::nan("")
                               : corner_error(cv::Matx33d(H), truth_h(s, k), s.frames[0].size()));
  }
  semservo::bench::accuracy(st, semservo::bench::rms(ours), semservo::bench::rms(theirs));
  const std::string sz = std::to_string(st.range(0));
  st.SetLabel("ORB homography per frame (reference cached) " + sz + "x" + sz +
              "|cv::ORB + cv::BFMatcher + cv::findHomography" +
              (cache ? ", reference cached" : ", both images per call (thesis)") +
              "|corner RMS px vs truth");
}

/// RMS grey-level difference between a corrected frame and the reference, inside the central
/// 80 % (away from the undefined border).
double rms_to_reference(const cv::Mat& corrected, const cv::Mat& ref) {
  const cv::Rect c(ref.cols / 10, ref.rows / 10, ref.cols * 8 / 10, ref.rows * 8 / 10);
  cv::Mat a, b;
  corrected(c).convertTo(a, CV_64F);
  ref(c).convertTo(b, CV_64F);
  return cv::norm(a, b, cv::NORM_L2) / std::sqrt(static_cast<double>(c.area()));
}

// The correction warp against cv::warpPerspective (inverse map, bilinear) with the true
// homography of each frame; accuracy = RMS grey-level difference from the reference frame in the
// central 80 % (the frames' own noise, 15-20 dB, is its floor).
void BM_Peer_Warp(benchmark::State& st) {
  const auto& s = sequence(static_cast<int>(st.range(0)));
  const std::size_t n = s.frames.size() - 1;
  auto peer = [&](std::size_t k) {
    cv::Mat out;
    cv::warpPerspective(s.frames[k], out, cv::Mat(truth_h(s, k)), s.frames[k].size(),
                        cv::INTER_LINEAR | cv::WARP_INVERSE_MAP);
    return out;
  };
  const bool ok = semservo::bench::compare(
      st,
      [&](std::size_t i) {
        const std::size_t k = 1 + i % n;
        return !correct_drift(s.frames[k], truth_h(s, k)).image.empty();
      },
      [&](std::size_t i) { return !peer(1 + i % n).empty(); });
  if (!ok) return;
  std::vector<double> ours, theirs;
  for (std::size_t k = 1; k <= n; ++k) {
    ours.push_back(rms_to_reference(correct_drift(s.frames[k], truth_h(s, k)).image, s.frames[0]));
    theirs.push_back(rms_to_reference(peer(k), s.frames[0]));
  }
  semservo::bench::accuracy(st, semservo::bench::rms(ours), semservo::bench::rms(theirs));
  const std::string sz = std::to_string(st.range(0));
  st.SetLabel("correction warp (true shift) " + sz + "x" + sz +
              "|cv::warpPerspective, INTER_LINEAR + WARP_INVERSE_MAP|grey-level RMS vs "
              "reference");
}

/// Rotation pairs for log-polar: the reference and the same scene rotated by a known angle
/// (plus a sub-pixel shift), 15-20 dB; truth in degrees.
struct RotationPairs {
  cv::Mat reference;
  std::vector<cv::Mat> frames;
  std::vector<double> angle_deg;
};
const RotationPairs& rotation_pairs() {
  static const RotationPairs p = [] {
    RotationPairs out;
    const cv::Mat render = semservo::testing::render_gold_on_carbon(768, 77u);
    std::mt19937 rng(78);
    out.reference =
        semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 18, 1, 1, rng);
    for (double a : {0.7, -1.9, 3.3, -5.0, 4.4}) {
      out.frames.push_back(semservo::testing::degrade(
          semservo::testing::rotate_translate_crop(render, 512, a, 1.3, -0.6, nullptr), 17, 1.05,
          0.95, rng));
      out.angle_deg.push_back(a);
    }
    return out;
  }();
  return p;
}

// Log-polar rotation per frame (reference cached) on rotation pairs: CPU time and the worst
// rotation error against the truth (target <= 0.005 deg).
void BM_LogPolar_RotationPairs(benchmark::State& st) {
  const RotationPairs& p = rotation_pairs();
  RegistrationOptions o;
  o.method = RegistrationMethod::LogPolar;
  Registrar reg(o);
  reg.set_reference(p.reference);
  std::size_t k = 0;
  for (auto _ : st) benchmark::DoNotOptimize(reg.register_frame(p.frames[k++ % p.frames.size()]));
  double worst = 0;
  for (std::size_t i = 0; i < p.frames.size(); ++i) {
    const Registration r = reg.register_frame(p.frames[i]);
    if (!r.ok) {
      st.SkipWithError(("log-polar refused a rotation pair: " + r.reason).c_str());
      return;
    }
    worst = std::max(worst, std::abs(r.rotation_deg - p.angle_deg[i]));
  }
  st.counters["max_rot_err_deg"] = worst;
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
BENCHMARK(BM_Peer_PhaseCorrelation)
    ->Args({512, 0})
    ->Args({512, 1})
    ->Args({2048, 0})
    ->Args({2048, 1})
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Peer_OrbHomography)->Args({512, 0})->Args({512, 1})->Unit(benchmark::kMillisecond);
BENCHMARK(BM_Peer_Warp)->Arg(512)->Arg(2048)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_LogPolar_RotationPairs)->Unit(benchmark::kMillisecond);

SEMSERVO_BENCH_MAIN()
