// The default quality gate (tasks::quality_gate): a frame passes when it holds structure,
// judged against the noise floor the frame itself shows, not against one SNR figure.
#include <cmath>
#include <cstdio>
#include <memory>

#include <catch2/catch.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/tasks/task.hpp"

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
