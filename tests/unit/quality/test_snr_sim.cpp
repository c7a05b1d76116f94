// SNR accuracy on the simulated SEM: a noisy world and a noise-free twin at the same settings
// give the image-domain truth std(clean) / std(noisy - clean).
#include <catch2/catch.hpp>

#include <cmath>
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
