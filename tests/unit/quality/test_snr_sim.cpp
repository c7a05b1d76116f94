// SNR accuracy on the simulated SEM: a noisy world and a noise-free twin at the same settings
// give the image-domain truth std(clean) / std(noisy - clean).
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <memory>

#include "semservo/sim/world.hpp"
#include "semservo/vision/snr.hpp"

using namespace semservo;

namespace {

std::shared_ptr<sim::World> world(bool noise, int bit_depth) {
  sim::WorldConfig c;
  c.specimen = "gold_on_carbon";
  c.seed = 5;
  c.drift = "none";
  c.bit_depth = bit_depth;
  if (!noise) {
    c.shot_noise = false;
    c.detector_noise = 0;
  }
  return std::make_shared<sim::World>(c);
}

void set_all(sim::World& a, sim::World& b, const char* name, double v) {
  REQUIRE_FALSE(a.set_param(name, v));
  REQUIRE_FALSE(b.set_param(name, v));
}

double std_of(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0];
}

}  // namespace

TEST_CASE("default SNR estimator matches the simulator's image SNR", "[unit][snr][sim]") {
  for (int bits : {8, 16}) {
    auto noisy = world(true, bits);
    auto clean = world(false, bits);
    // Histogram inside the range, as an operator sets it (saturation clips the noise too).
    set_all(*noisy, *clean, "brightness", 35);
    set_all(*noisy, *clean, "contrast", 30);
    set_all(*noisy, *clean, "focus_step", std::round(noisy->truth().best_focus_step));
    for (double mag : {10000.0, 25000.0}) {
      set_all(*noisy, *clean, "magnification", mag);
      for (double dwell : {200.0, 1500.0, 10000.0}) {
        set_all(*noisy, *clean, "dwell_ns", dwell);
        auto a = noisy->acquire();
        auto b = clean->acquire();
        REQUIRE(a.ok());
        REQUIRE(b.ok());
        cv::Mat1f n, c;
        (*a)->image.convertTo(n, CV_32F);
        (*b)->image.convertTo(c, CV_32F);
        const double truth = 20 * std::log10(std_of(c) / std_of(n - c));
        const auto e = vision::estimate_snr((*a)->image);
        INFO(bits << "-bit, " << mag << "x, " << dwell << " ns: truth " << truth << " dB, got "
                  << e.snr_db << " dB (simulator truth " << noisy->truth().snr_db << ")");
        CHECK(std::abs(e.snr_db - truth) <= 0.5);
        CHECK(e.noise_std == Approx(std_of(n - c)).epsilon(0.05));
      }
    }
  }
}

// The end-to-end demo's image-quality point: the default brightness/contrast (50/50), where
// 4-22 % of a gold-on-carbon frame saturates, strong drift, 512 px at 10,000x, 1000 ns. The
// simulator's truth must be the SNR of the image it delivered (a noise-free twin's frame is
// the reference), and the default estimator must agree with it. A truth taken before clipping
// read 0.8-1.4 dB above both.
TEST_CASE("simulator truth and estimator agree on saturated frames (demo operating point)",
          "[unit][snr][sim]") {
  for (std::uint64_t seed : {1, 2, 3}) {
    std::shared_ptr<sim::World> w[2];
    for (int k = 0; k < 2; ++k) {
      sim::WorldConfig c;
      c.specimen = "gold_on_carbon";
      c.seed = seed;
      c.drift = "strong";
      if (k == 1) {
        c.shot_noise = false;
        c.detector_noise = 0;
      }
      w[k] = std::make_shared<sim::World>(c);
    }
    set_all(*w[0], *w[1], "width", 512);
    set_all(*w[0], *w[1], "height", 512);
    set_all(*w[0], *w[1], "dwell_ns", 1000);
    double clipped = 0;
    for (int f = 0; f < 3; ++f) {
      auto a = w[0]->acquire();
      auto b = w[1]->acquire();
      REQUIRE(a.ok());
      REQUIRE(b.ok());
      cv::Mat1f n, c;
      (*a)->image.convertTo(n, CV_32F);
      (*b)->image.convertTo(c, CV_32F);
      const double twin = 20 * std::log10(std_of(c) / std_of(n - c));
      const double truth = w[0]->truth().snr_db;
      const auto e = vision::estimate_snr((*a)->image);
      clipped = std::max(clipped, vision::clipped_fraction((*b)->image).total());
      INFO("seed " << seed << " frame " << f << ": twin " << twin << " dB, simulator truth "
                   << truth << " dB, estimate " << e.snr_db << " dB");
      CHECK(truth == Approx(twin).margin(0.02));
      CHECK(std::abs(e.snr_db - truth) <= 0.5);
    }
    if (seed == 2) CHECK(clipped > 0.1);  // the point is a saturated one
  }
}

// The simulator's "fast scan, real detector" preset at its default operating point (gold on
// carbon, 10,000x, 512 x 512, 360 ns, 8 bit): row offset and gain, 0.3 px jitter, hum and the
// detector's bandwidth at once, the frame undersampled (the 2-D filter's hard case). The
// default estimator against the truth's noise split over 8 specimens (seeds): measured SNR MAE
// 0.39 dB (reads low, never high), line share MAE 0.034, jitter MAE 0.020 px, along-scan
// correlation MAE 0.010 (`sim_experiments artefacts --frames 1`).
TEST_CASE("default SNR estimator on the fast-scan preset at the default operating point",
          "[unit][snr][sim]") {
  double err_db = 0, err_line = 0, err_jit = 0, err_corr = 0, worst_high_db = -1e9;
  const int n = 8;
  for (std::uint64_t seed = 1; seed <= n; ++seed) {
    sim::WorldConfig c;
    c.seed = seed;
    c.artefacts = sim::ScanArtefacts::preset("fast_scan_real_detector");
    sim::World w(c);
    auto f = w.acquire();
    REQUIRE(f.ok());
    const sim::Truth t = w.truth();
    const vision::SnrEstimate e = vision::estimate_snr((*f)->image);
    INFO("seed " << seed << ": truth " << t.snr_db << " dB, line " << t.noise.line_noise_fraction
                 << ", jitter " << t.noise.jitter_px_rms << " px; estimate " << e.snr_db
                 << " dB, line " << e.line_noise_fraction << ", jitter " << e.jitter_px);
    CHECK(t.noise.line_noise_fraction > 0.2);
    err_db += std::abs(e.snr_db - t.snr_db) / n;
    worst_high_db = std::max(worst_high_db, e.snr_db - t.snr_db);
    err_line += std::abs(e.line_noise_fraction - t.noise.line_noise_fraction) / n;
    err_jit += std::abs(e.jitter_px - t.noise.jitter_px_rms) / n;
    err_corr += std::abs(e.scan_correlation - t.noise.scan_correlation) / n;
  }
  CHECK(err_db <= 0.5);
  CHECK(worst_high_db <= 0.5);  // never lets a frame through as better than it is
  CHECK(err_line <= 0.05);
  CHECK(err_jit <= 0.05);
  CHECK(err_corr <= 0.05);
}
