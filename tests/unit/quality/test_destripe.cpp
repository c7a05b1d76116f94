// Destriping (line offset/gain correction) against truth: noise-free simulator frames and the
// Artimagen snr-lines set, with row gains and offsets whose values are known.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/csv.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/destripe.hpp"
#include "semservo_test/artimagen.hpp"
#include "synthetic.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

/// Known per-row gains and offsets (grey levels) applied to an image.
struct Rows {
  std::vector<double> gain, offset;
};

Rows random_rows(int n, double gain_sd, double offset_sd, std::uint64_t seed) {
  cv::RNG rng(seed);
  Rows r;
  for (int y = 0; y < n; ++y) {
    r.gain.push_back(1 + rng.gaussian(gain_sd));
    r.offset.push_back(rng.gaussian(offset_sd));
  }
  return r;
}

/// gain_y * img + offset_y, as float.
cv::Mat1f apply_rows(const cv::Mat1f& img, const Rows& r) {
  cv::Mat1f out(img.size());
  for (int y = 0; y < img.rows; ++y) {
    const auto g = static_cast<float>(r.gain[y]), o = static_cast<float>(r.offset[y]);
    for (int x = 0; x < img.cols; ++x) out(y, x) = g * img(y, x) + o;
  }
  return out;
}

/// clean + white Gaussian noise of `sigma`, as float.
cv::Mat1f with_noise(const cv::Mat1f& clean, double sigma, std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat1f noise(clean.size());
  rng.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  return clean + noise;
}

cv::Mat1f to_f(const cv::Mat& m) {
  cv::Mat1f f;
  m.convertTo(f, CV_32F);
  return f;
}

/// Row means of m.
std::vector<double> row_means(const cv::Mat1f& m) {
  cv::Mat1f r;
  cv::reduce(m, r, 1, cv::REDUCE_AVG, CV_32F);
  return {r.begin(), r.end()};
}

double mean_of(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return s / static_cast<double>(v.size());
}

double var_of(const std::vector<double>& v) {
  const double m = mean_of(v);
  double s = 0;
  for (double x : v) s += (x - m) * (x - m);
  return s / static_cast<double>(v.size());
}

double correlation(const std::vector<double>& a, const std::vector<double>& b) {
  const double ma = mean_of(a), mb = mean_of(b);
  double sab = 0, saa = 0, sbb = 0;
  for (std::size_t i = 0; i < a.size(); ++i) {
    sab += (a[i] - ma) * (b[i] - mb);
    saa += (a[i] - ma) * (a[i] - ma);
    sbb += (b[i] - mb) * (b[i] - mb);
  }
  return sab / std::sqrt(saa * sbb);
}

/// RMS of a - b after removing the mean difference (a global level is not observable).
double rms_diff(const std::vector<double>& a, const std::vector<double>& b) {
  std::vector<double> d(a.size());
  for (std::size_t i = 0; i < a.size(); ++i) d[i] = a[i] - b[i];
  return std::sqrt(var_of(d));
}

/// The row-stripe variance of (m - clean): variance over rows of each row's mean difference.
double stripe_var(const cv::Mat1f& m, const cv::Mat1f& clean) {
  return var_of(row_means(m - clean));
}

double rms_of(const cv::Mat1f& m) { return std::sqrt(cv::mean(m.mul(m))[0]); }

/// True per-row stripe in the row means: (g - 1) * rowmean(clean) + o.
std::vector<double> true_stripe(const cv::Mat1f& clean, const Rows& r) {
  auto m = row_means(clean);
  for (std::size_t y = 0; y < m.size(); ++y) m[y] = (r.gain[y] - 1) * m[y] + r.offset[y];
  return m;
}

struct Score {
  double gain_corr = 0, offset_corr = 0, stripe_corr = 0;
  double gain_rms = 0, offset_rms = 0, stripe_rms = 0, stripe_sd = 0;
  double stripe_var_drop = 0;  ///< 1 - stripe var after / before
  double rms_before = 0, rms_after = 0;
};

Score score(const cv::Mat& raw, const cv::Mat1f& clean, const Rows& truth,
            const vision::DestripeResult& d) {
  Score s;
  const cv::Mat1f rawf = to_f(raw), out = to_f(d.image);
  s.gain_corr = correlation(d.gain, truth.gain);
  s.offset_corr = correlation(d.offset, truth.offset);
  s.gain_rms = rms_diff(d.gain, truth.gain);
  s.offset_rms = rms_diff(d.offset, truth.offset);
  const auto ts = true_stripe(clean, truth), es = row_means(rawf - out);
  s.stripe_corr = correlation(es, ts);
  s.stripe_rms = rms_diff(es, ts);
  s.stripe_sd = std::sqrt(var_of(ts));
  s.stripe_var_drop = 1 - stripe_var(out, clean) / stripe_var(rawf, clean);
  s.rms_before = rms_of(rawf - clean);
  s.rms_after = rms_of(out - clean);
  return s;
}

void print(const std::string& what, const Score& s, const vision::DestripeResult& d) {
  std::printf(
      "%-28s gain r %.3f rms %.4f | offset r %.3f rms %.3f | stripe r %.3f rms %.3f of sd %.3f | "
      "stripe var -%.1f %% | rms %.3f -> %.3f | rows %d\n",
      what.c_str(), s.gain_corr, s.gain_rms, s.offset_corr, s.offset_rms, s.stripe_corr,
      s.stripe_rms, s.stripe_sd, 100 * s.stripe_var_drop, s.rms_before, s.rms_after,
      d.rows_corrected);
}

fs::path lines_dir() { return semservo::test::artimagen_dir("snr-lines"); }

/// One frame of a noisy world and its noise-free twin at the same settings.
struct SimPair {
  cv::Mat noisy, clean;
};

SimPair sim_pair(const std::string& specimen, double dwell_ns, std::uint64_t seed) {
  std::shared_ptr<sim::World> w[2];
  for (int k = 0; k < 2; ++k) {
    sim::WorldConfig c;
    c.specimen = specimen;
    c.seed = seed;
    c.drift = "none";
    c.stage_rotation_deg = 0;
    if (k == 1) {
      c.shot_noise = false;
      c.detector_noise = 0;
    }
    w[k] = std::make_shared<sim::World>(c);
  }
  const double focus = std::round(w[0]->truth().best_focus_step);
  for (auto& x : w) {
    REQUIRE_FALSE(x->set_param("brightness", 35));
    REQUIRE_FALSE(x->set_param("contrast", 30));
    REQUIRE_FALSE(x->set_param("width", 512));
    REQUIRE_FALSE(x->set_param("height", 512));
    REQUIRE_FALSE(x->set_param("dwell_ns", dwell_ns));
    REQUIRE_FALSE(x->set_param("focus_step", focus));
  }
  auto a = w[0]->acquire();
  auto b = w[1]->acquire();
  REQUIRE(a.ok());
  REQUIRE(b.ok());
  return {(*a)->image, (*b)->image};
}

}  // namespace

TEST_CASE("destripe recovers known row gains and offsets on the simulator",
          "[unit][destripe][sim]") {
  for (const char* specimen : {"gold_on_carbon", "microparts", "chessboard"}) {
    const SimPair p = sim_pair(specimen, 1000, 7);
    const cv::Mat1f clean = to_f(p.clean);
    const cv::Mat1f noisy = to_f(p.noisy);
    const double noise_sd = test::std_of(noisy - clean);
    // Row terms carrying about as much variance as the white noise (a fast scan's share).
    const double mean = cv::mean(clean)[0];
    const Rows truth = random_rows(clean.rows, 0.5 * noise_sd / mean, 0.5 * noise_sd, 11);
    cv::Mat raw;
    apply_rows(noisy, truth).convertTo(raw, CV_8U);
    const auto d = vision::destripe(raw);
    const Score s = score(raw, clean, truth, d);
    print(specimen, s, d);
    INFO(specimen);
    // Measured (seed 7): stripe r 0.90-0.94, stripe var -80.2..-87.5 %, gain r 0.32-0.63,
    // offset r 0.67-0.72, RMS error to the clean frame down 14-16 %. What is left is mostly the
    // specimen's own row-to-row structure, which the frame alone cannot tell from a stripe.
    CHECK(s.stripe_corr >= 0.88);
    CHECK(s.stripe_rms <= 0.5 * s.stripe_sd);
    CHECK(s.stripe_var_drop >= 0.78);
    CHECK(s.gain_corr >= 0.25);
    CHECK(s.offset_corr >= 0.6);
    CHECK(s.rms_after <= 0.9 * s.rms_before);
    CHECK(d.rows_corrected >= clean.rows / 2);
    CHECK(cv::mean(d.image)[0] == Approx(cv::mean(raw)[0]).margin(0.05));
  }
}

TEST_CASE("destripe on the Artimagen snr-lines set matches each row's true gain and offset",
          "[unit][destripe][artimagen]") {
  const fs::path dir = lines_dir();
  if (!fs::exists(dir / "truth.csv")) {
    WARN("snr-lines images not found at " << dir << ": skipped");
    return;
  }
  for (const char* name : {"line_09", "line_11", "line_13", "line_15", "line_17", "line_19"}) {
    const cv::Mat raw =
        cv::imread((dir / (std::string(name) + ".png")).string(), cv::IMREAD_UNCHANGED);
    const cv::Mat cl =
        cv::imread((dir / "clean" / (std::string(name) + ".png")).string(), cv::IMREAD_UNCHANGED);
    REQUIRE(raw.type() == CV_8UC1);
    REQUIRE(cl.type() == CV_8UC1);
    const auto t = io::read_csv(dir / "rows" / (std::string(name) + ".csv"));
    const std::size_t gi = t.column("gain"), oi = t.column("offset");
    Rows truth;
    for (const auto& cells : t.rows) {
      truth.gain.push_back(std::stod(cells[gi]));
      truth.offset.push_back(255 * std::stod(cells[oi]));  // 0..1 units -> grey levels
    }
    REQUIRE(truth.gain.size() == static_cast<std::size_t>(raw.rows));
    const auto d = vision::destripe(raw);
    const Score s = score(raw, to_f(cl), truth, d);
    print(name, s, d);
    INFO(name);
    // Measured: stripe r 0.92-0.96, stripe var -82.0..-89.0 %, gain r 0.71-0.82, offset r
    // 0.84-0.87, RMS error to the clean image down 16-19 %.
    CHECK(s.stripe_corr >= 0.9);
    CHECK(s.stripe_var_drop >= 0.8);
    CHECK(s.gain_corr >= 0.65);
    CHECK(s.offset_corr >= 0.8);
    CHECK(s.rms_after <= 0.87 * s.rms_before);
    CHECK(d.image.type() == CV_8UC1);
  }
}

namespace {

/// Full-width horizontal bands (40 and 160 grey levels, 6-40 rows high) over a grain texture,
/// and thin bright lines (2 rows, a quarter of the width): edges that run along the scan lines.
cv::Mat1f banded_scene(std::uint64_t seed) {
  cv::Mat1f img = test::grain_scene(512, 512, 0, seed) * 0.3f;
  cv::RNG rng(seed + 1);
  bool high = false;
  for (int y = 0; y < img.rows;) {
    const int h = rng.uniform(6, 41);
    img.rowRange(y, std::min(img.rows, y + h)) += high ? 160.0f - 40.0f : 0.0f;
    high = !high;
    y += h;
  }
  img += 40.0f;
  for (int y = 20; y < img.rows; y += 45) img(cv::Rect(100, y, 128, 2)) += 60.0f;
  cv::GaussianBlur(img, img, cv::Size(), 1.0);
  return img;
}

}  // namespace

TEST_CASE("destripe leaves a specimen's horizontal edges alone", "[unit][destripe]") {
  const cv::Mat1f clean = banded_scene(3);
  cv::Mat raw = test::add_noise(clean, 4.0, 5, CV_8U);
  SECTION("no stripes: the correction stays small beside the edges' 120 grey levels") {
    const auto d = vision::destripe(raw);
    const auto change = row_means(to_f(raw) - to_f(d.image));
    const double rms_change = std::sqrt(var_of(change) + mean_of(change) * mean_of(change));
    double worst = 0;
    for (double c : change) worst = std::max(worst, std::abs(c));
    std::printf("banded, no stripes: row-mean change RMS %.3f, worst row %.3f grey levels\n",
                rms_change, worst);
    // Measured: 0.82 grey levels RMS, worst row 10 (next to an edge, where the median's window
    // straddles it), against edges of 120 grey levels.
    CHECK(rms_change <= 1.0);
    CHECK(worst <= 12);
  }
  SECTION("with stripes: removed except next to the edges") {
    const Rows truth = random_rows(clean.rows, 0.02, 3.0, 21);
    apply_rows(with_noise(clean, 4.0, 5), truth).convertTo(raw, CV_8U);
    const auto d = vision::destripe(raw);
    const Score s = score(raw, clean, truth, d);
    print("banded, stripes", s, d);
    // Measured: stripe var -66.7 %, stripe r 0.82: rows along an edge are left alone.
    CHECK(s.stripe_var_drop >= 0.6);
    CHECK(s.stripe_corr >= 0.78);
  }
}

TEST_CASE("destripe keeps the type, the mean and the range of 16-bit images", "[unit][destripe]") {
  const cv::Mat1f clean = test::grain_scene(256, 256, 1.2, 9);
  const Rows truth = random_rows(clean.rows, 0.03, 4.0, 2);
  cv::Mat raw16;
  apply_rows(with_noise(clean, 3.0, 4), truth).convertTo(raw16, CV_16U, 257.0);
  const auto d = vision::destripe(raw16);
  REQUIRE(d.image.type() == CV_16UC1);
  REQUIRE(d.image.size() == raw16.size());
  CHECK(cv::mean(d.image)[0] == Approx(cv::mean(raw16)[0]).epsilon(1e-4));
  const Score s = score(raw16, clean * 257.0,
                        Rows{truth.gain,
                             [&] {
                               auto o = truth.offset;
                               for (auto& v : o) v *= 257.0;
                               return o;
                             }()},
                        d);
  print("16-bit grains", s, d);
  CHECK(s.stripe_var_drop >= 0.8);
  CHECK(d.gain.size() == 256);
  CHECK(d.offset.size() == 256);
  // A frame near full scale: corrected values clip to the type's range, never wrap.
  cv::Mat bright = raw16 + cv::Scalar(60000);
  const auto b = vision::destripe(bright);
  double lo = 0, hi = 0;
  cv::minMaxLoc(b.image, &lo, &hi);
  CHECK(hi == 65535);
  CHECK(lo > 30000);
}

TEST_CASE("destripe with offsets only leaves the gains at 1", "[unit][destripe]") {
  const cv::Mat1f clean = test::grain_scene(256, 256, 1.2, 4);
  const Rows truth = random_rows(clean.rows, 0.0, 4.0, 8);
  cv::Mat raw;
  apply_rows(with_noise(clean, 3.0, 6), truth).convertTo(raw, CV_8U);
  vision::DestripeOptions o;
  o.fit_gain = false;
  const auto d = vision::destripe(raw, o);
  for (double g : d.gain) REQUIRE(g == 1.0);
  const Score s = score(raw, clean, truth, d);
  print("grains, offsets only", s, d);
  CHECK(s.offset_corr >= 0.9);
  CHECK(s.stripe_var_drop >= 0.8);
}

TEST_CASE("destripe a float image and a constant one", "[unit][destripe]") {
  const cv::Mat1f flat(64, 64, 100.0f);
  const auto d = vision::destripe(flat);
  REQUIRE(d.image.type() == CV_32FC1);
  CHECK(cv::norm(d.image, flat, cv::NORM_INF) < 1e-3);
  CHECK(d.rows_corrected == 0);
  CHECK(d.stripe_std < 1e-4);
}

TEST_CASE("destripe refuses bad input with a clear message", "[unit][destripe]") {
  using Catch::Matchers::Contains;
  CHECK_THROWS_WITH(vision::destripe(cv::Mat()), Contains("empty image"));
  CHECK_THROWS_WITH(vision::destripe(cv::Mat(32, 32, CV_8UC3, cv::Scalar::all(9))),
                    Contains("unsupported image type CV_8UC3"));
  CHECK_THROWS_WITH(vision::destripe(cv::Mat(32, 32, CV_64FC1, cv::Scalar(1))),
                    Contains("unsupported image type CV_64FC1"));
  CHECK_THROWS_WITH(vision::destripe(cv::Mat(2, 32, CV_8UC1, cv::Scalar(1))),
                    Contains("at least 8 columns and 3 rows"));
  cv::Mat1f nan(32, 32, 1.0f);
  nan(3, 4) = std::numeric_limits<float>::quiet_NaN();
  CHECK_THROWS_WITH(vision::destripe(nan), Contains("NaN or infinite"));
  const cv::Mat ok(32, 32, CV_8UC1, cv::Scalar(7));
  vision::DestripeOptions o;
  o.reference_rows = 0;
  CHECK_THROWS_WITH(vision::destripe(ok, o), Contains("reference_rows"));
  o = {};
  o.iterations = 0;
  CHECK_THROWS_WITH(vision::destripe(ok, o), Contains("iterations"));
  o = {};
  o.smooth_px = 4;
  CHECK_THROWS_WITH(vision::destripe(ok, o), Contains("smooth_px"));
  o = {};
  o.gain_prior_sd = 0;
  CHECK_THROWS_WITH(vision::destripe(ok, o), Contains("gain_prior_sd"));
}

// What the correction does to a frame without stripes: the specimen's own row-to-row structure
// read as stripes. Measured: removed 1.17-1.40 grey levels (gold on carbon, whose texture has
// the most), 0.005-0.73 (microparts), 0.47-1.08 (chessboard); the same on the noise-free twin
// (1.17, 0.009, 0.47): a floor set by the specimen, not by the noise.
TEST_CASE("destripe on stripe-free simulator frames changes rows by little",
          "[unit][destripe][sim]") {
  for (const char* specimen : {"gold_on_carbon", "microparts", "chessboard"}) {
    for (double dwell : {200.0, 1000.0, 10000.0}) {
      const SimPair p = sim_pair(specimen, dwell, 7);
      const cv::Mat1f clean = to_f(p.clean);
      const auto d = vision::destripe(p.noisy);
      const double before = stripe_var(to_f(p.noisy), clean);
      const double after = stripe_var(to_f(d.image), clean);
      std::printf("%s %g ns, no stripes: stripe var %.4f -> %.4f, removed %.3f, rows %d\n",
                  specimen, dwell, before, after, d.stripe_std, d.rows_corrected);
      INFO(specimen << " " << dwell << " ns");
      CHECK(d.stripe_std <= 1.6);
      CHECK(after <= before + 2.0);
    }
  }
}
