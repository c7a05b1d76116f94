// The default quality gate (tasks::quality_gate): a frame passes when it holds structure,
// judged against the noise floor the frame itself shows, not against one SNR figure.
#include <cmath>
#include <cstdio>
#include <memory>
#include <random>
#include <vector>

#include <catch2/catch.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/tasks/task.hpp"
#include "semservo/vision/quality_monitor.hpp"

using namespace semservo;

namespace {

core::Frame frame_of(const cv::Mat& image, std::uint64_t seq = 1) {
  core::Frame f;
  f.header.sequence = seq;
  f.header.width = image.cols;
  f.header.height = image.rows;
  f.header.bit_depth = image.depth() == CV_8U ? 8 : 16;
  f.image = image;
  return f;
}

core::FramePtr acquire(sim::World& w) {
  auto f = w.acquire();
  REQUIRE(f.ok());
  return *f;
}

}  // namespace

TEST_CASE("the default quality gate refuses noise-only frames with a reason",
          "[unit][tasks][gate]") {
  const tasks::QualityGate gate = tasks::quality_gate();
  cv::RNG rng(7);
  int k = 0;
  for (int size : {64, 256, 512}) {
    for (int depth : {CV_8U, CV_16U}) {
      for (int seed = 0; seed < 8; ++seed) {
        cv::Mat m(size, size, depth);
        rng.fill(m, cv::RNG::NORMAL, depth == CV_8U ? 128 : 30000, depth == CV_8U ? 25 : 6000);
        const auto v = gate(frame_of(m, ++k));
        INFO(size << " px, depth " << depth << ": " << v.reason);
        CHECK_FALSE(v.passed);
        CHECK_THAT(v.reason, Catch::Contains("holds no structure"));
      }
    }
  }
  // Noise correlated along the scan lines (a detector's bandwidth) and line-to-line brightness
  // flicker are not structure either.
  cv::Mat n(256, 256, CV_32F), smeared;
  rng.fill(n, cv::RNG::NORMAL, 0, 20);
  const cv::Mat1f kernel = (cv::Mat1f(1, 3) << 0.25f, 0.5f, 0.25f);
  cv::filter2D(n, smeared, CV_32F, kernel);
  for (int y = 0; y < smeared.rows; ++y) smeared.row(y) += rng.gaussian(15);
  cv::Mat m8;
  smeared.convertTo(m8, CV_8U, 1, 128);
  CHECK_FALSE(gate(frame_of(m8)).passed);
  CHECK_FALSE(gate(frame_of(cv::Mat(64, 64, CV_8U, cv::Scalar(200)))).passed);  // a blank frame

  // The simulated SEM with a detector that gives only noise (detector noise 500x the default,
  // contrast 0) at its best focus.
  sim::WorldConfig c;
  c.detector_noise = 10;
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("contrast", 0));
  REQUIRE_FALSE(w.set_param("focus_step", std::round(w.truth().best_focus_step)));
  for (int i = 0; i < 3; ++i) {
    const auto v = gate(*acquire(w));
    INFO(v.reason);
    CHECK_FALSE(v.passed);
    CHECK(std::abs(v.structure_sigma) < 5);
  }
}

// The 6 dB floor that was the default refused these: at the default operating point (512 x 512,
// 360 ns, gold on carbon, 10,000x) the frame at the nearest focus step reads 5-7 dB, one step
// off 2 dB, and an autofocus search frame (central 256 x 256 at 180 ns) less.
TEST_CASE("the default quality gate accepts the default operating point's frames",
          "[unit][tasks][gate]") {
  const tasks::QualityGate gate = tasks::quality_gate();
  const tasks::QualityGate floor6 = tasks::snr_gate(6);
  sim::World w{sim::WorldConfig{}};
  const double best = std::round(w.truth().best_focus_step);
  int refused_by_floor = 0;
  for (double step : {best - 1, best, best + 1}) {
    REQUIRE_FALSE(w.set_param("focus_step", step));
    for (bool search : {false, true}) {
      REQUIRE_FALSE(w.set_param("scan_w", search ? 256 : 0));
      REQUIRE_FALSE(w.set_param("scan_h", search ? 256 : 0));
      REQUIRE_FALSE(w.set_param("scan_x", search ? 128 : 0));
      REQUIRE_FALSE(w.set_param("scan_y", search ? 128 : 0));
      REQUIRE_FALSE(w.set_param("dwell_ns", search ? 180 : 360));
      const auto f = acquire(w);
      const auto v = gate(*f);
      std::printf(
          "default operating point, step %.0f%s: %dx%d, SNR %.1f dB, structure %.1f sigma (r "
          "%.3f)\n",
          step, search ? " (search frame)" : "", f->image.cols, f->image.rows, v.snr_db,
          v.structure_sigma, v.line_correlation);
      INFO("step " << step << (search ? " search" : "") << ": " << v.reason);
      CHECK(v.passed);
      CHECK(v.structure_sigma > 50);
      if (!floor6(*f).passed) ++refused_by_floor;
    }
  }
  CHECK(refused_by_floor >= 4);  // the old default
  // An SNR floor, where a task or site sets one, still applies, and says so.
  REQUIRE_FALSE(w.set_param("focus_step", best + 1));
  const auto f = acquire(w);
  const auto v = floor6(*f);
  CHECK_FALSE(v.passed);
  CHECK_THAT(v.reason, Catch::Contains("below the gate's 6.0 dB"));
}

TEST_CASE("the default gate's jitter ceiling: impossible values refused, +inf is none",
          "[unit][tasks][gate][jitter]") {
  for (double bad : {-0.5, std::nan("")}) {
    tasks::QualityCriteria c;
    c.max_jitter_px = bad;
    INFO(bad);
    CHECK_THROWS_WITH(tasks::quality_gate(c), Catch::Contains("max_jitter_px"));
  }
  // The simulator without scan artefacts has no line jitter: its frames pass a 0.3 px ceiling
  // just as they pass no ceiling, and the verdict carries the jitter the estimate saw.
  tasks::QualityCriteria c;
  c.max_jitter_px = 0.3;
  const tasks::QualityGate with = tasks::quality_gate(c);
  const tasks::QualityGate without = tasks::quality_gate();
  sim::World w{sim::WorldConfig{}};
  REQUIRE_FALSE(w.set_param("focus_step", std::round(w.truth().best_focus_step)));
  for (int i = 0; i < 3; ++i) {
    const auto f = acquire(w);
    const auto v = with(*f);
    INFO(v.reason);
    CHECK(v.passed);
    CHECK(v.passed == without(*f).passed);
    CHECK(v.jitter_px >= 0);
    CHECK(v.jitter_px <= 0.3);
  }
}

namespace {

/// A simulated gold-on-carbon frame without noise (8-bit grey levels as float), at 25,000x,
/// where the beam spans about a pixel as the SNR estimator needs.
cv::Mat1f clean_sim_frame() {
  sim::WorldConfig c;
  c.drift = "none";
  c.bit_depth = 16;
  c.shot_noise = false;
  c.detector_noise = 0;
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("magnification", 25000));
  REQUIRE_FALSE(w.set_param("focus_step", std::round(w.truth().best_focus_step)));
  cv::Mat1f out;
  acquire(w)->image.convertTo(out, CV_32F, 1.0 / 257.0);
  return out;
}

/// `clean` with each line shifted along x by its own Gaussian sub-pixel amount of RMS `jitter`
/// (bicubic resampling), then white noise for `snr_db`; `truth_px` is the realised RMS shift.
cv::Mat jittered_frame(const cv::Mat1f& clean, double jitter, double snr_db, std::uint64_t seed,
                       double& truth_px) {
  std::mt19937_64 gen(seed);
  std::normal_distribution<double> unit(0.0, 1.0);
  cv::Mat1f map_x(clean.size()), map_y(clean.size());
  double sum2 = 0;
  for (int y = 0; y < clean.rows; ++y) {
    const double d = jitter * unit(gen);
    sum2 += d * d;
    for (int x = 0; x < clean.cols; ++x) {
      map_x(y, x) = float(x - d);
      map_y(y, x) = float(y);
    }
  }
  truth_px = std::sqrt(sum2 / clean.rows);
  cv::Mat1f shifted;
  cv::remap(clean, shifted, map_x, map_y, cv::INTER_CUBIC, cv::BORDER_REFLECT);
  cv::Scalar mu, sd;
  cv::meanStdDev(shifted, mu, sd);
  cv::Mat1f noise(clean.size());
  cv::RNG(seed).fill(noise, cv::RNG::NORMAL, 0, sd[0] / std::pow(10.0, snr_db / 20));
  cv::Mat out;
  cv::Mat1f(shifted + noise).convertTo(out, CV_8U);
  return out;
}

}  // namespace

// End to end: line jitter added to a clean frame with a known RMS, measured by the default SNR
// estimator, and refused by both gates (the tasks' default gate and the quality monitor's) once
// it is above their limit; the same frame without jitter passes.
TEST_CASE("both quality gates refuse a frame with real scan-line jitter above max_jitter_px",
          "[unit][tasks][gate][jitter]") {
  const cv::Mat1f clean = clean_sim_frame();
  tasks::QualityCriteria c;
  c.max_jitter_px = 0.15;
  const tasks::QualityGate gate = tasks::quality_gate(c);
  vision::QualityMonitorConfig mc;
  mc.gate.min_snr_db = 6;
  mc.gate.max_jitter_px = 0.15;
  vision::QualityMonitor monitor(mc);
  std::uint64_t seq = 0;
  for (std::uint64_t seed : {1, 2, 3}) {
    for (double jitter : {0.0, 0.3}) {
      double truth = 0;
      core::Frame f = frame_of(jittered_frame(clean, jitter, 15, seed, truth), ++seq);
      f.header.scan_end_ns = std::int64_t(seq) * 1'000'000'000;
      const auto v = gate(f);
      const vision::FrameQuality& q = monitor.add_frame(f);
      const vision::GateDecision d = monitor.gate();
      std::printf("jitter %.3f px RMS (truth), seed %d: estimated %.3f px, SNR %.1f dB; %s\n",
                  truth, int(seed), v.jitter_px, v.snr_db, d.reason.c_str());
      INFO("jitter truth " << truth << " px, estimated " << v.jitter_px << ": " << v.reason << " / "
                           << d.reason);
      CHECK(std::abs(v.jitter_px - truth) <= 0.05);
      CHECK(q.snr.jitter_px == v.jitter_px);  // the same estimate in both
      CHECK(d.jitter_px == v.jitter_px);
      if (jitter == 0) {
        CHECK(v.passed);
        CHECK(d.ok);
      } else {
        CHECK_FALSE(v.passed);
        CHECK_THAT(v.reason,
                   Catch::StartsWith("frame " + std::to_string(seq) + " scan-line jitter ") &&
                       Catch::Contains("px RMS above the 0.15 px limit"));
        CHECK_FALSE(d.ok);
        CHECK_THAT(d.reason, Catch::StartsWith("scan-line jitter ") &&
                                 Catch::Contains("above the 0.15 px limit"));
      }
    }
  }
}

TEST_CASE("a task's own SNR floor keeps the site's jitter ceiling", "[unit][tasks][gate][jitter]") {
  const cv::Mat1f clean = clean_sim_frame();
  double truth = 0;
  const core::Frame f = frame_of(jittered_frame(clean, 0.3, 15, 4, truth), 1);
  tasks::QualityCriteria site;
  site.max_jitter_px = 0.15;
  // A servo task with min_snr_db = -100: the floor is its own, the jitter ceiling the site's.
  const auto with_site = tasks::snr_gate(-100, site)(f);
  INFO("jitter " << truth << " px RMS: " << with_site.reason);
  CHECK_FALSE(with_site.passed);
  CHECK_THAT(with_site.reason, Catch::Contains("above the 0.15 px limit"));
  CHECK(with_site.threshold_db == -100);
  // Without a site ceiling the same frame passes the floor and the structure criterion.
  CHECK(tasks::snr_gate(-100)(f).passed);
}
