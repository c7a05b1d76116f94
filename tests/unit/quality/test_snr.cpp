#include <catch2/catch.hpp>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/csv.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo_test/artimagen.hpp"
#include "synthetic.hpp"

using namespace semservo::vision;
namespace fs = std::filesystem;

namespace {

SnrEstimate snr(const cv::Mat& img, const std::string& method = "", int k = 5) {
  SnrOptions o;
  o.method = method;
  o.median_kernel = k;
  return estimate_snr(img, o);
}

/// True SNR of a noisy integer image against the float clean image (same grey scale).
double true_snr_db(const cv::Mat1f& clean, const cv::Mat& noisy, double scale = 1.0) {
  cv::Mat1f n;
  noisy.convertTo(n, CV_32F, 1.0 / scale);
  return 20 * std::log10(semservo::test::std_of(clean) / semservo::test::std_of(n - clean));
}

fs::path artimagen_dir() { return semservo::test::artimagen_dir("snr"); }

struct TruthRow {
  std::string file;
  double snr_8bit_db = 0;
};

std::vector<TruthRow> read_truth(const fs::path& csv) {
  const auto t = semservo::io::read_csv(csv);
  const std::size_t file = t.column("file"), snr = t.column("snr_8bit_db");
  std::vector<TruthRow> rows;
  for (const auto& cells : t.rows)
    if (cells.size() > std::max(file, snr) && !cells[file].empty())
      rows.push_back({cells[file], std::stod(cells[snr])});
  return rows;
}

}  // namespace

TEST_CASE("default SNR estimator is accurate on the Artimagen set", "[unit][snr]") {
  const fs::path dir = artimagen_dir();
  if (!fs::exists(dir / "truth.csv")) {
    WARN("Artimagen images not found at " << dir << ": skipped");
    return;
  }
  const auto rows = read_truth(dir / "truth.csv");
  REQUIRE(rows.size() >= 10);
  double sum_abs = 0;
  double sum_abs_median5 = 0;
  for (const auto& r : rows) {
    const cv::Mat img = cv::imread((dir / r.file).string(), cv::IMREAD_UNCHANGED);
    REQUIRE(!img.empty());
    const auto e = snr(img);
    INFO(r.file << " truth " << r.snr_8bit_db << " got " << e.snr_db);
    CHECK(e.method == std::string(kDefaultSnrMethod));
    CHECK(std::abs(e.snr_db - r.snr_8bit_db) <= 0.5);
    if (r.snr_8bit_db < 11) CHECK(std::abs(e.snr_db - r.snr_8bit_db) <= 1.0);
    sum_abs += std::abs(e.snr_db - r.snr_8bit_db);
    sum_abs_median5 += std::abs(snr(img, "median", 5).snr_db - r.snr_8bit_db);
  }
  const double mae = sum_abs / rows.size();
  CHECK(mae <= 0.5);
  // The thesis' median method is several times less accurate here (it removes fine structure).
  CHECK(sum_abs_median5 / rows.size() > 4 * mae);
}

TEST_CASE("default SNR estimator is accurate on synthetic images with Gaussian noise",
          "[unit][snr]") {
  for (double beam : {1.0, 1.6}) {
    const cv::Mat1f clean = semservo::test::grain_scene(384, 384, beam, 21);
    const double s = semservo::test::std_of(clean);
    for (int depth : {CV_8U, CV_16U}) {
      double sum_abs = 0;
      int n = 0;
      for (double target = 10; target <= 30; target += 5) {
        const double sigma = s / std::pow(10.0, target / 20);
        const cv::Mat noisy = semservo::test::add_noise(clean, sigma, 1000 + n, depth);
        const double truth = true_snr_db(clean, noisy, depth == CV_8U ? 1.0 : 257.0);
        const auto e = snr(noisy);
        INFO("beam " << beam << " depth " << depth << " truth " << truth << " got " << e.snr_db);
        CHECK(std::abs(e.snr_db - truth) <= 0.5);
        // noise_std and signal_std are in the image's own grey levels
        const double scale = depth == CV_8U ? 1.0 : 257.0;
        CHECK(e.signal_std == Approx(s * scale).epsilon(0.03));
        sum_abs += std::abs(e.snr_db - truth);
        ++n;
      }
      CHECK(sum_abs / n <= 0.25);
    }
  }
}

TEST_CASE("default SNR estimator handles signal-dependent (Poisson) noise", "[unit][snr]") {
  const cv::Mat1f clean = semservo::test::grain_scene(384, 384, 1.2, 8);
  std::mt19937_64 rng(77);
  for (double electrons_per_level : {0.3, 3.0, 30.0}) {
    cv::Mat1w noisy(clean.size());
    for (int y = 0; y < clean.rows; ++y) {
      for (int x = 0; x < clean.cols; ++x) {
        std::poisson_distribution<int> p(std::max(0.0f, clean(y, x)) * electrons_per_level);
        noisy(y, x) =
            cv::saturate_cast<std::uint16_t>(std::lround(p(rng) / electrons_per_level * 100));
      }
    }
    const double truth = true_snr_db(clean, noisy, 100.0);
    const auto e = snr(noisy);
    INFO("electrons per level " << electrons_per_level << " truth " << truth << " got "
                                << e.snr_db);
    CHECK(std::abs(e.snr_db - truth) <= 0.5);
  }
}

TEST_CASE("thesis median method follows eq. 3.9-3.13", "[unit][snr]") {
  const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.0, 3);
  const cv::Mat noisy = semservo::test::add_noise(clean, 6.0, 5, CV_8U);
  const auto e = snr(noisy, "median", 5);
  CHECK(e.method == "median");
  // Recompute by hand: f_hat = median, n = g - f_hat, SNR = 20 log10(std(f_hat) / std(n)).
  const cv::Mat f_hat = median_filter(noisy, 5);
  cv::Mat1f g, f;
  noisy.convertTo(g, CV_32F);
  f_hat.convertTo(f, CV_32F);
  const double expected =
      20 * std::log10(semservo::test::std_of(f) / semservo::test::std_of(g - f));
  CHECK(e.snr_db == Approx(expected).margin(1e-3));
  CHECK(e.noise_std == Approx(semservo::test::std_of(g - f)).epsilon(1e-4));
  // The filter removes real fine structure: at high SNR the median method under-reads a lot,
  // the more so the larger the kernel.
  const cv::Mat clean_ish = semservo::test::add_noise(clean, 0.5, 6, CV_8U);
  const double truth = true_snr_db(clean, clean_ish);
  const double m3 = snr(clean_ish, "median", 3).snr_db;
  const double m7 = snr(clean_ish, "median", 7).snr_db;
  CHECK(m3 < truth - 3);
  CHECK(m7 < m3);
  CHECK(std::abs(snr(clean_ish).snr_db - truth) < 1.0);
  // Histogram equalisation is an optional first step and stays finite.
  SnrOptions o;
  o.method = "median";
  o.equalize_histogram = true;
  CHECK(std::isfinite(estimate_snr(noisy, o).snr_db));
}

TEST_CASE("16-bit median filter matches a brute-force median", "[unit][snr]") {
  cv::Mat1w img(23, 31);
  cv::RNG rng(4);
  rng.fill(img, cv::RNG::UNIFORM, 0, 65536);
  for (int k : {3, 5, 7, 9, 17}) {
    const cv::Mat out = median_filter(img, k);
    cv::Mat padded;
    cv::copyMakeBorder(img, padded, k / 2, k / 2, k / 2, k / 2, cv::BORDER_REPLICATE);
    int mismatches = 0;
    for (int y = 0; y < img.rows; ++y) {
      for (int x = 0; x < img.cols; ++x) {
        std::vector<std::uint16_t> v;
        for (int dy = 0; dy < k; ++dy)
          for (int dx = 0; dx < k; ++dx) v.push_back(padded.at<std::uint16_t>(y + dy, x + dx));
        std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
        mismatches += out.at<std::uint16_t>(y, x) != v[v.size() / 2];
      }
    }
    INFO("k = " << k);
    CHECK(mismatches == 0);
  }
}

TEST_CASE("16-bit histogram equalisation spreads the grey levels monotonically", "[unit][snr]") {
  cv::Mat1w img(64, 64);
  for (int y = 0; y < 64; ++y)
    for (int x = 0; x < 64; ++x) img(y, x) = std::uint16_t(1000 + 3 * x + y);
  const cv::Mat1w eq = equalize_histogram(img);
  double lo = 0, hi = 0;
  cv::minMaxLoc(eq, &lo, &hi);
  CHECK(lo == 0);
  CHECK(hi == 65535);
  for (int x = 1; x < 64; ++x) CHECK(eq(0, x) >= eq(0, x - 1));
}

TEST_CASE("every SNR method gives finite results and the ROI selects the region", "[unit][snr]") {
  const cv::Mat1f clean = semservo::test::grain_scene(200, 160, 1.0, 12);
  const cv::Mat noisy = semservo::test::add_noise(clean, 5.0, 13, CV_8U);
  const cv::Rect roi(30, 20, 90, 70);
  for (const auto& m : snr_method_names()) {
    INFO(m);
    SnrOptions o;
    o.method = m;
    const auto whole = estimate_snr(noisy, o);
    CHECK(std::isfinite(whole.snr_db));
    CHECK(whole.method == m);
    o.roi = roi;
    const auto part = estimate_snr(noisy, o);
    o.roi = {};
    const auto crop = estimate_snr(noisy(roi).clone(), o);
    CHECK(part.snr_db == Approx(crop.snr_db));
  }
}

TEST_CASE("no estimator reports the no-noise cap on a noisy image", "[unit][snr]") {
  // acf_foi (Thong et al.'s 2R(1) - R(2)) did, on every Artimagen image at 16 dB and above: the
  // beam blur bends the autocorrelation down near lag 0, so the extrapolation overshoots R(0).
  for (double snr_db : {16.0, 20.0, 26.0}) {
    const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.0, 31);
    const cv::Mat noisy = semservo::test::add_noise(
        clean, semservo::test::std_of(clean) / std::pow(10.0, snr_db / 20), 5, CV_8U);
    for (const auto& m : snr_method_names()) {
      INFO(m << " at " << snr_db << " dB");
      SnrOptions o;
      o.method = m;
      CHECK(estimate_snr(noisy, o).snr_db < kSnrCapDb);
    }
  }
  const fs::path dir = artimagen_dir();
  if (!fs::exists(dir / "truth.csv")) return;
  for (const auto& r : read_truth(dir / "truth.csv")) {
    const cv::Mat img = cv::imread((dir / r.file).string(), cv::IMREAD_UNCHANGED);
    REQUIRE(!img.empty());
    for (const auto& m : snr_method_names()) {
      INFO(r.file << " " << m);
      SnrOptions o;
      o.method = m;
      CHECK(estimate_snr(img, o).snr_db < kSnrCapDb);
    }
  }
}

TEST_CASE("SNR edge cases: clear errors, never NaN", "[unit][snr]") {
  const cv::Mat1b constant(64, 64, std::uint8_t(90));
  for (const auto& m : snr_method_names()) {
    INFO(m);
    const auto e = snr(constant, m);
    CHECK(std::isfinite(e.snr_db));
    CHECK(e.noise_std == 0.0);
    CHECK(e.signal_std == 0.0);
    CHECK(e.snr_db == kSnrFloorDb);
  }
  // A noise-free ramp: some signal, no noise -> capped.
  cv::Mat1w ramp(64, 64);
  for (int y = 0; y < 64; ++y)
    for (int x = 0; x < 64; ++x) ramp(y, x) = std::uint16_t(100 * x);
  CHECK(snr(ramp).snr_db == kSnrCapDb);
  // Pure noise has no signal: the SNR is very low but finite.
  cv::Mat1b noise(128, 128);
  cv::RNG rng(1);
  rng.fill(noise, cv::RNG::NORMAL, 128, 20);
  const auto pn = snr(noise);
  CHECK(std::isfinite(pn.snr_db));
  CHECK(pn.snr_db < 0.0);
  CHECK(pn.noise_std == Approx(20).epsilon(0.05));
  // Saturated 16-bit image with a few structures.
  cv::Mat1w sat(128, 128, std::uint16_t(65535));
  cv::circle(sat, {64, 64}, 20, cv::Scalar(0), cv::FILLED);
  for (const auto& m : snr_method_names()) {
    INFO(m);
    CHECK(std::isfinite(snr(sat, m).snr_db));
  }
  // Errors name what was wrong.
  CHECK_THROWS_WITH(snr(cv::Mat()), Catch::Contains("empty image"));
  CHECK_THROWS_WITH(snr(cv::Mat1f(32, 32, 1.f)), Catch::Contains("8- or 16-bit"));
  CHECK_THROWS_WITH(snr(constant, "magic"), Catch::Contains("unknown method 'magic'"));
  CHECK_THROWS_WITH(snr(constant, "median", 4), Catch::Contains("odd, 3..17"));
  CHECK_THROWS_WITH(snr(constant, "median", 19), Catch::Contains("odd, 3..17"));
  SnrOptions o;
  o.roi = cv::Rect(60, 60, 10, 10);
  CHECK_THROWS_WITH(estimate_snr(constant, o), Catch::Contains("outside"));
  o.roi = cv::Rect(0, 0, 5, 5);
  CHECK_THROWS_WITH(estimate_snr(constant, o), Catch::Contains("too small"));
  o.roi = cv::Rect(0, 0, 12, 12);
  o.method = "median";
  o.median_kernel = 15;
  CHECK_THROWS_WITH(estimate_snr(constant, o), Catch::Contains("too small"));
  CHECK_THROWS_AS(median_filter(constant, 2), std::invalid_argument);
}

TEST_CASE("noise correlated along the fast-scan axis is caught by the slow-scan guard",
          "[unit][snr]") {
  // A detector with a 3-pixel response along the line: the 2-D filter alone would read this
  // noise ~17x too low (and call pure noise 12 dB); the slow-scan estimate takes over.
  const cv::Mat1f clean = semservo::test::grain_scene(384, 384, 1.2, 41);
  const double s = semservo::test::std_of(clean);
  cv::RNG rng(8);
  for (double target : {10.0, 15.0, 20.0}) {
    cv::Mat1f white(clean.size());
    rng.fill(white, cv::RNG::NORMAL, 0.0, 1.0);
    cv::Mat1f k = (cv::Mat1f(1, 3) << 0.5f, 0.7071f, 0.5f);
    k /= std::sqrt(cv::norm(k, cv::NORM_L2SQR));
    cv::Mat1f noise;
    cv::filter2D(white, noise, -1, k);
    noise *= s / std::pow(10.0, target / 20) / semservo::test::std_of(noise);
    cv::Mat img;
    cv::Mat1f(clean + noise).convertTo(img, CV_16U, 100.0);
    const double truth = true_snr_db(clean, img, 100.0);
    const auto e = snr(img);
    INFO("truth " << truth << " got " << e.snr_db << " (" << e.method << ")");
    CHECK(e.method == "highpass_slow_scan");
    CHECK(std::abs(e.snr_db - truth) <= 1.0);
    CHECK(std::abs(snr(img, "highpass_slow_scan").snr_db - truth) <= 1.0);
  }
  // Pure correlated noise is not mistaken for signal.
  cv::Mat1f white(256, 256);
  rng.fill(white, cv::RNG::NORMAL, 0.0, 20.0);
  cv::Mat1f noise;
  cv::filter2D(white, noise, -1, cv::Mat1f(1, 3, 1.0f / 3));
  cv::Mat img;
  cv::Mat1f(noise + 128.0f).convertTo(img, CV_8U);
  CHECK(snr(img).snr_db < 3.0);
}

TEST_CASE("structure: neighbour-line correlation in noise standard deviations",
          "[unit][snr][structure]") {
  cv::RNG rng(11);
  // Noise alone: sigma ~ N(0, 1) whatever the noise level or the image size.
  double worst = 0;
  for (int seed = 0; seed < 40; ++seed) {
    cv::Mat1f n(96 + seed, 128, 0.0f);
    rng.fill(n, cv::RNG::NORMAL, 0, 1 + seed);
    cv::Mat img;
    cv::Mat1f(n + 128.0f).convertTo(img, CV_8U);
    worst = std::max(worst, std::abs(estimate_structure(img).sigma));
  }
  CHECK(worst < 4.5);
  // A probe-blurred texture: neighbouring lines alike; flicker from line to line is ignored.
  cv::Mat1f t(128, 128), blurred;
  rng.fill(t, cv::RNG::NORMAL, 0, 40);
  cv::GaussianBlur(t, blurred, cv::Size(0, 0), 2.0);
  cv::Mat img;
  cv::Mat1f(blurred * 6 + 128.0f).convertTo(img, CV_8U);
  const auto s = estimate_structure(img);
  CHECK(s.line_correlation > 0.85);
  CHECK(s.sigma == Approx(s.line_correlation * std::sqrt(128.0 * 127.0)));
  cv::Mat1f flicker(128, 128);
  for (int y = 0; y < 128; ++y) flicker.row(y).setTo(rng.gaussian(30));
  cv::Mat1f(flicker + 128.0f).convertTo(img, CV_8U);
  CHECK(estimate_structure(img).sigma == 0);
  CHECK(estimate_structure(cv::Mat(16, 16, CV_16U, cv::Scalar(7))).sigma == 0);
  CHECK_THROWS_AS(estimate_structure(cv::Mat(4, 64, CV_8U, cv::Scalar(1))), std::invalid_argument);
}

TEST_CASE("clipped fraction counts the pixels at the ends of the grey scale",
          "[unit][snr][structure]") {
  cv::Mat m(10, 10, CV_8U, cv::Scalar(100));
  m(cv::Rect(0, 0, 10, 2)).setTo(0);
  m(cv::Rect(0, 9, 5, 1)).setTo(255);
  const auto c = clipped_fraction(m);
  CHECK(c.black == Approx(0.2));
  CHECK(c.white == Approx(0.05));
  CHECK(c.total() == Approx(0.25));
  CHECK(clipped_fraction(cv::Mat(4, 4, CV_16U, cv::Scalar(65535))).white == 1.0);
}
