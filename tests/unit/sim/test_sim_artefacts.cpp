// Scan artefacts of a real fast scan (line offset/gain, line-start jitter, mains hum, detector
// bandwidth) against the truth the simulator reports and the parameters configured; and the
// default configuration delivering the very frames it delivered before the artefacts existed.
#include <catch2/catch.hpp>
#include <cstdint>
#include <string>

#include "semservo/sim/world.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simtest::acquire;

namespace {

// FNV-1a over the pixel bytes, row by row.
std::uint64_t image_hash(const cv::Mat& m) {
  std::uint64_t h = 1469598103934665603ull;
  for (int y = 0; y < m.rows; ++y) {
    const auto* p = m.ptr<std::uint8_t>(y);
    for (std::size_t i = 0; i < m.cols * m.elemSize(); ++i) h = (h ^ p[i]) * 1099511628211ull;
  }
  return h;
}

struct HashCase {
  const char* specimen;
  int bits;
  double line_repeat, frame_repeat;
  std::uint64_t hashes[2];  // frames 1 and 2, recorded before the artefacts were built
};

}  // namespace

TEST_CASE("with the default config every frame is bit-identical to the frames before artefacts",
          "[unit][sim]") {
  const HashCase cases[] = {
      {"gold_on_carbon", 8, 1, 1, {0xdfdb4b94db8a0387ull, 0x0d415bbbdaa64400ull}},
      {"gold_on_carbon", 16, 1, 1, {0xefc53c986d68eacbull, 0x45ebb11a57b08c8eull}},
      {"microparts", 8, 2, 2, {0xc6c63c14f4f8e90bull, 0x6d39c4171e2dd70aull}},
      {"sio2_charging", 16, 1, 1, {0x0fcdf8bfffca796full, 0xedffd3545a3bc3d9ull}},
  };
  for (const HashCase& c : cases) {
    sim::WorldConfig cfg;
    cfg.specimen = c.specimen;
    cfg.bit_depth = c.bits;
    sim::World w(cfg);
    REQUIRE_FALSE(w.set_param("line_repeat", c.line_repeat));
    REQUIRE_FALSE(w.set_param("frame_repeat", c.frame_repeat));
    for (int f = 0; f < 2; ++f) {
      const std::uint64_t h = image_hash(acquire(w));
      CAPTURE(c.specimen, c.bits, f);
      CHECK(h == c.hashes[f]);
    }
  }
}

namespace {

// A noise-free 16-bit frame away from clipping: the image is its own clean twin.
sim::WorldConfig noise_free(const char* specimen = "gold_on_carbon") {
  sim::WorldConfig c = simtest::quiet(specimen);
  c.bit_depth = 16;
  c.shot_noise = false;
  c.detector_noise = 0;
  return c;
}

cv::Mat frame_at_low_contrast(const sim::WorldConfig& cfg) {
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("contrast", 30));
  return simtest::to_float(acquire(w));
}

// Shift s of row b against row a (b(x) = a(x + s)). The renderer reads its raster with linear
// interpolation, so for 0 <= s < 1 b = a + s (a(x+1) - a(x)) exactly (backward for s < 0): the
// sign from the central difference, then the least-squares s against the one-sided difference.
double row_shift(const cv::Mat& a, const cv::Mat& b, int y) {
  const double* ra = a.ptr<double>(y);
  const double* rb = b.ptr<double>(y);
  auto fit = [&](int lo, int hi) {
    double num = 0, den = 0;
    for (int x = 2; x < a.cols - 2; ++x) {
      const double g = (ra[x + hi] - ra[x + lo]) / (hi - lo);
      num += (rb[x] - ra[x]) * g, den += g * g;
    }
    return den > 0 ? num / den : 0.0;
  };
  const double s = fit(-1, 1);
  return s >= 0 ? fit(0, 1) : fit(-1, 0);
}

}  // namespace

TEST_CASE("line-start jitter shifts each line of the noise-free twin by its own sub-pixel amount",
          "[unit][sim]") {
  sim::WorldConfig still = noise_free();
  sim::WorldConfig jit = still;
  jit.artefacts.jitter_px_rms = 0.3;
  const cv::Mat a = frame_at_low_contrast(still);
  const cv::Mat b = frame_at_low_contrast(jit);
  const cv::Mat b2 = frame_at_low_contrast(jit);
  CHECK(cv::norm(b, b2, cv::NORM_INF) == 0.0);  // deterministic for a seed
  double s2 = 0, s_prev = 0, cross = 0, mean = 0;
  for (int y = 0; y < a.rows; ++y) {
    const double s = row_shift(a, b, y);
    s2 += s * s, mean += s;
    if (y > 0) cross += s * s_prev;
    s_prev = s;
  }
  const double rms = std::sqrt(s2 / a.rows);
  mean /= a.rows;
  CAPTURE(rms, mean, cross / s2);
  // 512 lines: the RMS of 512 draws of sd 0.3 is within +-0.03 (3 sigma); the shifts average
  // to zero and are independent from line to line.
  CHECK(rms == Approx(0.3).margin(0.03));
  CHECK(std::abs(mean) < 3 * 0.3 / std::sqrt(512.0));
  CHECK(std::abs(cross / s2) < 0.15);
}
