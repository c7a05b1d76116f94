// The default SNR estimator's noise structure on simulated frames: noise-free frames from the
// simulator (shot_noise off, detector_noise 0) and noise added here with known parameters:
// Poisson + read noise, per-row offset and gain, noise correlated along x (a causal AR(1)
// filter, the detector's bandwidth), per-row Fourier-shift jitter of the clean frame (signal).
// The truth is measured on the realised noise (noisy - clean), as in truth.csv of snr-lines.
#include <catch2/catch.hpp>

#include <cmath>
#include <complex>
#include <cstdint>
#include <memory>
#include <random>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/vision/snr.hpp"

using namespace semservo;

namespace {

// 25,000x: the beam spans about a pixel, as the 2-D difference needs (at 10,000x the frame is
// undersampled and real signal sits at the Nyquist corner; snr.hpp).
constexpr double kMagnification = 25000;

/// A noise-free 512x512 gold-on-carbon frame in 8-bit grey levels (float, 16-bit precision).
cv::Mat1f clean_frame(std::uint64_t seed) {
  sim::WorldConfig c;
  c.specimen = "gold_on_carbon";
  c.seed = seed;
  c.drift = "none";
  c.bit_depth = 16;
  c.shot_noise = false;
  c.detector_noise = 0;
  sim::World w(c);
  for (const auto& [name, v] : {std::pair{"width", 512.0},
                                {"height", 512.0},
                                {"brightness", 35.0},
                                {"contrast", 30.0},
                                {"magnification", kMagnification}}) {
    REQUIRE_FALSE(w.set_param(name, v));
  }
  REQUIRE_FALSE(w.set_param("focus_step", std::round(w.truth().best_focus_step)));
  auto f = w.acquire();
  REQUIRE(f.ok());
  cv::Mat1f out;
  (*f)->image.convertTo(out, CV_32F, 1.0 / 257.0);
  return out;
}

double variance(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0] * sd[0];
}

/// Shifts each row by shift[y] px along x (exact Fourier shift of the mirrored row).
cv::Mat1f jitter_rows(const cv::Mat1f& img, const std::vector<double>& shift) {
  const int w = img.cols;
  cv::Mat1f out(img.size());
  for (int y = 0; y < img.rows; ++y) {
    cv::Mat1f row(1, 2 * w);
    for (int x = 0; x < w; ++x) row(0, x) = row(0, 2 * w - 1 - x) = img(y, x);
    cv::Mat spec;
    cv::dft(row, spec, cv::DFT_COMPLEX_OUTPUT);
    const int n = 2 * w;
    for (int k = 0; k < n; ++k) {
      const int f = k <= n / 2 ? k : k - n;
      std::complex<float>& z = spec.at<std::complex<float>>(0, k);
      z *= std::polar(1.0f, float(-2 * M_PI * f * shift[y] / n));
    }
    cv::Mat back;
    cv::idft(spec, back, cv::DFT_COMPLEX_OUTPUT | cv::DFT_SCALE);
    for (int x = 0; x < w; ++x) out(y, x) = back.at<std::complex<float>>(0, x).real();
  }
  return out;
}

struct NoiseSpec {
  double snr_db = 15;     // target
  double line_share = 0;  // of the noise variance in row offsets and gains (half each)
  double rho = 0;         // AR(1) correlation along x of the non-row noise (Gaussian)
  double jitter_px = 0;   // RMS row shift of the clean frame
  int depth = CV_8U;
};

struct NoiseTruth {
  double snr_db, line_fraction, jitter_px, rho1;
};

/// Adds noise of `spec` to the clean frame; returns the noisy image and the realised truth.
std::pair<cv::Mat, NoiseTruth> make_noisy(const cv::Mat1f& clean0, const NoiseSpec& spec,
                                          std::uint64_t seed) {
  std::mt19937_64 gen(seed);
  std::normal_distribution<double> unit(0.0, 1.0);
  std::vector<double> shift(clean0.rows, 0.0);
  double shift2 = 0;
  for (auto& d : shift) {
    d = spec.jitter_px * unit(gen);
    shift2 += d * d;
  }
  const cv::Mat1f clean = spec.jitter_px > 0 ? jitter_rows(clean0, shift) : clean0;
  const double signal_var = variance(clean);
  const double mean = cv::mean(clean)[0];
  const double noise_var = signal_var / std::pow(10.0, spec.snr_db / 10);
  const double row_var = spec.line_share * noise_var;  // half offset, half gain
  const double offset_sd = std::sqrt(row_var / 2);
  const double gain_sd = std::sqrt(row_var / 2) / mean;
  const double pixel_var = noise_var - row_var;
  cv::Mat1f noisy(clean.size());
  if (spec.rho == 0) {  // Poisson (variance = mean * 255 / dose grey levels^2) + read noise
    const double read_sd = 0.3 * std::sqrt(pixel_var);
    const double dose = mean * 255.0 / (pixel_var - read_sd * read_sd);
    for (int y = 0; y < clean.rows; ++y)
      for (int x = 0; x < clean.cols; ++x) {
        std::poisson_distribution<int> p(std::max(0.0, double(clean(y, x))) / 255.0 * dose);
        noisy(y, x) = float(p(gen) / dose * 255.0 + read_sd * unit(gen));
      }
  } else {  // Gaussian through a causal AR(1) filter along the scan
    const double sd = std::sqrt(pixel_var), c = std::sqrt(1 - spec.rho * spec.rho);
    for (int y = 0; y < clean.rows; ++y) {
      double n = sd * unit(gen);
      for (int x = 0; x < clean.cols; ++x) {
        if (x > 0) n = spec.rho * n + c * sd * unit(gen);
        noisy(y, x) = float(clean(y, x) + n);
      }
    }
  }
  const cv::Mat1f pixel_noise = noisy - clean;  // before the row terms
  for (int y = 0; y < clean.rows; ++y) {
    const double g = gain_sd * unit(gen), o = offset_sd * unit(gen);
    for (int x = 0; x < clean.cols; ++x) noisy(y, x) += float(g * clean(y, x) + o);
  }
  cv::Mat img;
  noisy.convertTo(img, spec.depth, spec.depth == CV_8U ? 1.0 : 257.0);
  cv::Mat1f back, n;
  img.convertTo(back, CV_32F, spec.depth == CV_8U ? 1.0 : 1.0 / 257.0);
  n = back - clean;
  const double nv = variance(n);
  cv::Mat1f row_means;
  cv::reduce(n, row_means, 1, cv::REDUCE_AVG);
  double c0 = 0, c1 = 0;  // lag-1 correlation along x of the pixel (non-row) noise
  const cv::Mat1f& p = pixel_noise;
  const double pm = cv::mean(p)[0];
  for (int y = 0; y < p.rows; ++y)
    for (int x = 0; x + 1 < p.cols; ++x) {
      c0 += (p(y, x) - pm) * (p(y, x) - pm);
      c1 += (p(y, x) - pm) * (p(y, x + 1) - pm);
    }
  return {img, NoiseTruth{10 * std::log10(signal_var / nv), variance(row_means) / nv,
                          std::sqrt(shift2 / double(shift.size())), c1 / c0}};
}

struct Trial {
  NoiseTruth truth;
  vision::SnrEstimate e;
  double white_db;  // the white-noise estimator's reading (the default before)
};

/// Mean absolute SNR errors of the default and the white-noise estimator over trials.
struct Errors {
  double sum = 0, sum_white = 0;
  int n = 0;
  void add(const Trial& t) {
    sum += std::abs(t.e.snr_db - t.truth.snr_db);
    sum_white += std::abs(t.white_db - t.truth.snr_db);
    ++n;
  }
  double mae() const { return sum / n; }
  double mae_white() const { return sum_white / n; }
};

/// Noise of `spec` on the clean frame, and the estimators' reading of it.
Trial trial(const cv::Mat1f& clean, const NoiseSpec& spec, std::uint64_t seed) {
  const auto [img, truth] = make_noisy(clean, spec, seed);
  vision::SnrOptions white;
  white.method = "highpass_white";
  return {truth, vision::estimate_snr(img), vision::estimate_snr(img, white).snr_db};
}

}  // namespace

TEST_CASE("default SNR on simulated frames: shot noise alone stays accurate, no false rows",
          "[unit][snr][structure_sim]") {
  const cv::Mat1f clean = clean_frame(11);
  Errors err;
  for (int depth : {CV_8U, CV_16U}) {
    for (double target : {5.0, 10.0, 15.0, 20.0, 25.0}) {
      const Trial t = trial(clean, {.snr_db = target, .depth = depth}, 100 + err.n);
      const auto& e = t.e;
      INFO((depth == CV_8U ? "8" : "16")
           << "-bit " << target << " dB: truth " << t.truth.snr_db << " got " << e.snr_db
           << " (white-noise estimator " << t.white_db << ") lf " << e.line_noise_fraction
           << " jitter " << e.jitter_px << " rho " << e.scan_correlation);
      CHECK(std::abs(e.snr_db - t.truth.snr_db) <= 0.15);
      CHECK(e.line_noise_fraction <= 0.01);
      CHECK(e.jitter_px <= 0.05);
      CHECK(std::abs(e.scan_correlation - t.truth.rho1) <= 0.03);
      err.add(t);
    }
  }
  CHECK(err.mae() <= 0.1);
  CHECK(err.mae_white() <= 0.1);  // the white-noise estimator was right here too
}

TEST_CASE("default SNR on simulated frames counts row offset and gain noise",
          "[unit][snr][structure_sim]") {
  const cv::Mat1f clean = clean_frame(12);
  Errors err;
  for (double share : {0.3, 0.4}) {
    for (double target : {5.0, 10.0, 15.0, 20.0, 25.0}) {
      const Trial t = trial(clean, {.snr_db = target, .line_share = share}, 200 + err.n);
      const auto& e = t.e;
      INFO("share " << share << ", " << target << " dB: truth " << t.truth.snr_db << " got "
                    << e.snr_db << " (white-noise estimator " << t.white_db << "); lf truth "
                    << t.truth.line_fraction << " got " << e.line_noise_fraction);
      CHECK(std::abs(e.snr_db - t.truth.snr_db) <= 0.5);
      CHECK(std::abs(e.line_noise_fraction - t.truth.line_fraction) <= 0.05);
      CHECK(e.jitter_px <= 0.05);
      err.add(t);
    }
  }
  CHECK(err.mae() <= 0.3);
  CHECK(err.mae_white() > 1.0);  // what the white-noise estimator misses
}

TEST_CASE("default SNR on simulated frames: noise correlated along the scan",
          "[unit][snr][structure_sim]") {
  const cv::Mat1f clean = clean_frame(13);
  for (double share : {0.0, 0.35}) {
    Errors err;
    for (double rho : {0.1, 0.2}) {
      for (double target : {5.0, 15.0, 25.0}) {
        const Trial t =
            trial(clean, {.snr_db = target, .line_share = share, .rho = rho}, 300 + err.n);
        const auto& e = t.e;
        INFO("rho " << rho << ", share " << share << ", " << target << " dB: truth "
                    << t.truth.snr_db << " got " << e.snr_db << " (white-noise estimator "
                    << t.white_db << "); rho1 truth " << t.truth.rho1 << " got "
                    << e.scan_correlation << "; lf truth " << t.truth.line_fraction << " got "
                    << e.line_noise_fraction << "; white " << e.white_noise_std);
        CHECK(std::abs(e.snr_db - t.truth.snr_db) <= 0.5);
        // At 25 dB what little signal passes the two x differences (and the texture row gains
        // leave in the residual) reads up to ~0.04 low.
        CHECK(std::abs(e.scan_correlation - t.truth.rho1) <= (target < 20 ? 0.03 : 0.05));
        CHECK(std::abs(e.line_noise_fraction - t.truth.line_fraction) <= 0.05);
        CHECK(e.method == "highpass");
        err.add(t);
      }
    }
    INFO("share " << share);
    CHECK(err.mae() <= 0.3);
    CHECK(err.mae_white() > err.mae());
  }
}

TEST_CASE("default SNR on simulated frames: scan-line jitter is measured and kept as signal",
          "[unit][snr][structure_sim]") {
  const cv::Mat1f clean = clean_frame(14);
  Errors err;
  for (double jitter : {0.15, 0.3}) {
    for (double target : {10.0, 15.0, 20.0}) {
      const NoiseSpec spec{.snr_db = target, .line_share = 0.35, .jitter_px = jitter};
      const Trial t = trial(clean, spec, 400 + err.n);
      const auto& e = t.e;
      INFO("jitter " << jitter << ", " << target << " dB: truth " << t.truth.snr_db << " got "
                     << e.snr_db << " (white-noise estimator " << t.white_db << "); jitter truth "
                     << t.truth.jitter_px << " got " << e.jitter_px << "; lf truth "
                     << t.truth.line_fraction << " got " << e.line_noise_fraction);
      CHECK(std::abs(e.snr_db - t.truth.snr_db) <= 0.5);
      CHECK(std::abs(e.jitter_px - t.truth.jitter_px) <= 0.05);
      CHECK(std::abs(e.line_noise_fraction - t.truth.line_fraction) <= 0.05);
      err.add(t);
    }
  }
  CHECK(err.mae() <= 0.3);
  CHECK(err.mae_white() > 1.0);
}

TEST_CASE("noise structure fields: small regions, flat images and other methods",
          "[unit][snr][structure_sim]") {
  const cv::Mat1f clean = clean_frame(15);
  const Trial t = trial(clean, {.snr_db = 12, .line_share = 0.35}, 500);
  REQUIRE(t.e.line_noise_fraction > 0.2);
  const cv::Mat img = make_noisy(clean, {.snr_db = 12, .line_share = 0.35}, 500).first;
  // Below 24 x 24 px there are too few rows for row statistics: white noise only.
  vision::SnrOptions small;
  small.roi = cv::Rect(100, 100, 20, 20);
  const auto s = vision::estimate_snr(img, small);
  CHECK(s.method == "highpass");
  CHECK(s.white_noise_std == s.noise_std);
  CHECK(s.line_noise_fraction == 0);
  CHECK(s.jitter_px == 0);
  // The fields belong to the default estimator; the others leave them 0.
  for (const char* m : {"highpass_white", "highpass_slow_scan", "immerkaer", "median"}) {
    vision::SnrOptions o;
    o.method = m;
    const auto e = vision::estimate_snr(img, o);
    INFO(m);
    CHECK(e.white_noise_std == 0);
    CHECK(e.line_noise_fraction == 0);
    CHECK(e.scan_correlation == 0);
    CHECK(e.jitter_px == 0);
  }
  // Flat frames and flat rows: finite, no structure.
  const std::vector<cv::Mat> flats = {cv::Mat(64, 64, CV_8U, cv::Scalar(100)),
                                      cv::Mat(64, 64, CV_16U, cv::Scalar(0))};
  for (const cv::Mat& flat : flats) {
    const auto e = vision::estimate_snr(flat);
    CHECK(std::isfinite(e.snr_db));
    CHECK(e.noise_std == 0);
    CHECK(e.line_noise_fraction == 0);
    CHECK(e.jitter_px == 0);
    CHECK(e.scan_correlation == 0);
  }
  cv::Mat1b stripes(64, 64);  // every row flat: pure row offsets, no signal along x
  for (int y = 0; y < 64; ++y) stripes.row(y).setTo(cv::Scalar((y * 37) % 200));
  const auto e = vision::estimate_snr(stripes);
  CHECK(std::isfinite(e.snr_db));
  CHECK(std::isfinite(e.line_noise_fraction));
}
