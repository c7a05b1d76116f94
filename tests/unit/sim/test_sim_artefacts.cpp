// Scan artefacts of a real fast scan (line offset/gain, line-start jitter, mains hum, detector
// bandwidth) against the truth the simulator reports and the parameters configured; and the
// default configuration delivering the very frames it delivered before the artefacts existed.
#include <catch2/catch.hpp>
#include <cmath>
#include <complex>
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

// Display gain 0.8 * 10^(-0.6) and offset 0.3: a 16-bit gold-on-carbon frame without clipping.
constexpr double kContrast = 20, kBrightness = 30;

// Grey levels (16 bit) per signal unit at contrast kContrast: 65535 * 0.8 * 10^((c - 50) / 50).
double grey_per_signal() { return 65535.0 * 0.8 * std::pow(10.0, (kContrast - 50) / 50.0); }
// Grey level of signal 0: 65535 (offset - gain / 2).
double grey_of_zero() {
  return 65535.0 * (0.5 + (kBrightness - 50) / 100.0) - 0.5 * grey_per_signal();
}

sim::WorldConfig quiet16(const char* specimen = "gold_on_carbon") {
  sim::WorldConfig c = simtest::quiet(specimen);
  c.bit_depth = 16;
  return c;
}

// The noise-free twin of cfg: no shot or detector noise, no line offset, gain or hum; jitter and
// bandwidth stay (they are signal). Same seed, so the same jitter draws.
sim::WorldConfig twin_of(sim::WorldConfig cfg) {
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  cfg.artefacts.line_offset_sd = 0;
  cfg.artefacts.line_gain_sd = 0;
  cfg.artefacts.hum_amplitude = 0;
  return cfg;
}

struct Shot {
  cv::Mat image;  // CV_64F
  sim::Truth truth;
};

// The first frame of a world at the test's display setting, scanned from start_s on.
Shot shoot(const sim::WorldConfig& cfg, double start_s = 0) {
  sim::World w(cfg);
  if (start_s > 0) w.advance_time_s(start_s);
  REQUIRE_FALSE(w.set_param("contrast", kContrast));
  REQUIRE_FALSE(w.set_param("brightness", kBrightness));
  const cv::Mat img = simtest::to_float(acquire(w));
  return {img, w.truth()};
}

// Delivered image minus its noise-free twin, and the twin.
struct Noise {
  cv::Mat d, clean;
  sim::Truth truth;
};

Noise noise_of(const sim::WorldConfig& cfg, double start_s = 0) {
  const Shot a = shoot(cfg, start_s), c = shoot(twin_of(cfg), start_s);
  return {a.image - c.image, c.image, a.truth};
}

std::vector<double> row_means(const cv::Mat& d) {
  std::vector<double> r(static_cast<std::size_t>(d.rows));
  for (int y = 0; y < d.rows; ++y) r[static_cast<std::size_t>(y)] = cv::mean(d.row(y))[0];
  return r;
}

double sd_of(const std::vector<double>& v) {
  double m = 0, m2 = 0;
  for (double x : v) m += x, m2 += x * x;
  m /= static_cast<double>(v.size());
  return std::sqrt(std::max(m2 / static_cast<double>(v.size()) - m * m, 0.0));
}

double variance(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0] * sd[0];
}

// Lag-1 correlation of d along x (dx = 1) or y, each row's mean removed first (for x: the
// within-line correlation; line stripes are counted by the line-noise fraction).
double lag1(const cv::Mat& d, bool along_x) {
  cv::Mat e = d.clone();
  for (int y = 0; y < e.rows; ++y) e.row(y) -= cv::mean(e.row(y))[0];
  double c0 = 0, c1 = 0;
  for (int y = 0; y < e.rows; ++y)
    for (int x = 0; x < e.cols; ++x) {
      const double v = e.at<double>(y, x);
      c0 += v * v;
      if (along_x && x + 1 < e.cols) c1 += v * e.at<double>(y, x + 1);
      if (!along_x && y + 1 < e.rows) c1 += v * e.at<double>(y + 1, x);
    }
  const double pairs = along_x ? double(e.rows) * (e.cols - 1) : double(e.rows - 1) * e.cols;
  return (c1 / pairs) / (c0 / double(e.total()));
}

double line_fraction(const cv::Mat& d) {
  const double v = sd_of(row_means(d));
  return v * v / variance(d);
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
  const sim::WorldConfig still = twin_of(quiet16());
  sim::WorldConfig jit = still;
  jit.artefacts.jitter_px_rms = 0.3;
  const Shot a = shoot(still), b = shoot(jit), b2 = shoot(jit);
  CHECK(cv::norm(b.image, b2.image, cv::NORM_INF) == 0.0);  // deterministic for a seed
  double s2 = 0, s_prev = 0, cross = 0, mean = 0;
  for (int y = 0; y < a.image.rows; ++y) {
    const double s = row_shift(a.image, b.image, y);
    s2 += s * s, mean += s;
    if (y > 0) cross += s * s_prev;
    s_prev = s;
  }
  const double rms = std::sqrt(s2 / a.image.rows);
  mean /= a.image.rows;
  CAPTURE(rms, mean, cross / s2, b.truth.noise.jitter_px_rms);
  // The truth reports the jitter applied; 512 draws of sd 0.3 have an RMS within +-0.03
  // (3 sigma); the shifts average to zero and are independent from line to line.
  CHECK(rms == Approx(b.truth.noise.jitter_px_rms).margin(0.005));
  CHECK(b.truth.noise.jitter_px_rms == Approx(0.3).margin(0.03));
  CHECK(a.truth.noise.jitter_px_rms == 0.0);
  CHECK(std::abs(mean) < 3 * 0.3 / std::sqrt(512.0));
  CHECK(std::abs(cross / s2) < 0.15);
  // Jitter is signal: the noise-free frame with jitter still has no noise.
  CHECK(b.truth.noise.total_std == 0.0);
}

TEST_CASE("per-line offset and gain: their sds measured from image - clean match the config",
          "[unit][sim]") {
  const double k = grey_per_signal();
  SECTION("offset") {
    sim::WorldConfig c = quiet16();
    c.artefacts.line_offset_sd = 0.02;
    const Noise n = noise_of(c);
    const std::vector<double> rm = row_means(n.d);
    // Row means carry the offset plus the white noise averaged over 512 px (its sd / sqrt(512)).
    const double white_rm = n.truth.noise.white_std / std::sqrt(512.0);
    const double off_sd = std::sqrt(std::max(sd_of(rm) * sd_of(rm) - white_rm * white_rm, 0.0));
    CAPTURE(off_sd, k * 0.02, n.truth.noise.line_offset_std, white_rm);
    // 512 lines: the sd of 512 draws is within 3 / sqrt(2 * 512) = 9 % of the configured one.
    CHECK(off_sd == Approx(k * 0.02).epsilon(0.09));
    // The truth has the draws' own sd; the row means also carry the white noise (its sampling
    // error in the estimate above is ~1.5 %).
    CHECK(n.truth.noise.line_offset_std == Approx(off_sd).epsilon(0.04));
    CHECK(n.truth.noise.line_gain_std == 0.0);
    CHECK(n.truth.noise.line_noise_fraction == Approx(line_fraction(n.d)).margin(0.002));
  }
  SECTION("gain multiplies signal and noise") {
    sim::WorldConfig c = quiet16();
    c.artefacts.line_gain_sd = 0.05;
    const Noise n = noise_of(c);
    // The same frame without the gain variation has the same pixel noise w (same seed). Each
    // row: d = (g - 1) (clean - c0) + g w, c0 the grey level of signal 0; least squares on (clean -
    // c0, w) gives g - 1 and g.
    sim::WorldConfig plain = c;
    plain.artefacts.line_gain_sd = 0;
    const Noise p = noise_of(plain);
    const double c0 = grey_of_zero();
    std::vector<double> slope, noise_gain;
    double worst = 0;
    for (int y = 0; y < n.d.rows; ++y) {
      double suu = 0, suw = 0, sww = 0, sud = 0, swd = 0;
      for (int x = 0; x < n.d.cols; ++x) {
        const double u = n.clean.at<double>(y, x) - c0, w = p.d.at<double>(y, x);
        const double d = n.d.at<double>(y, x);
        suu += u * u, suw += u * w, sww += w * w, sud += u * d, swd += w * d;
      }
      const double det = suu * sww - suw * suw;
      const double bu = (sww * sud - suw * swd) / det, bw = (suu * swd - suw * sud) / det;
      slope.push_back(bu), noise_gain.push_back(bw);
      worst = std::max(worst, std::abs(bw - bu - 1));
    }
    CAPTURE(sd_of(slope), sd_of(noise_gain), worst, n.truth.noise.line_gain_std);
    // 512 draws: the sd within 9 % (3 sigma) of the configured 0.05.
    CHECK(sd_of(slope) == Approx(0.05).epsilon(0.09));
    CHECK(sd_of(noise_gain) == Approx(sd_of(slope)).epsilon(0.01));
    CHECK(worst < 1e-3);  // the noise is multiplied by the same g as the signal
    // The truth's gain part: (g - 1) (clean - c0) over the frame.
    cv::Mat part(n.d.size(), CV_64F);
    for (int y = 0; y < n.d.rows; ++y)
      part.row(y) = (n.clean.row(y) - c0) * slope[static_cast<std::size_t>(y)];
    CHECK(n.truth.noise.line_gain_std == Approx(std::sqrt(variance(part))).epsilon(0.01));
    CHECK(p.truth.noise.line_gain_std == 0.0);
    CHECK(n.truth.noise.line_gain_std > 0.0);
  }
}
TEST_CASE("no clipping at the test's display setting", "[unit][sim]") {
  for (const char* spec : {"gold_on_carbon", "microparts"}) {
    const Shot s = shoot(quiet16(spec));
    double lo, hi;
    cv::minMaxLoc(s.image, &lo, &hi);
    CAPTURE(spec, lo, hi);
    CHECK(lo > 2000);
    CHECK(hi < 63000);
  }
}

namespace {

// Complex amplitude of the row means r_j at frequency f, each line at its scan time t_j (s):
// (2 / H) sum r_j exp(-i 2 pi f t_j); a sine of amplitude A and phase p gives A e^{i (p - pi/2)}.
std::complex<double> tone(const std::vector<double>& r, const std::vector<double>& t, double f) {
  std::complex<double> z = 0;
  for (std::size_t j = 0; j < r.size(); ++j)
    z += r[j] * std::exp(std::complex<double>(0, -2 * M_PI * f * t[j]));
  return z * (2.0 / static_cast<double>(r.size()));
}

}  // namespace

TEST_CASE("mains hum lands at each pixel's scan time: the row means of image - clean show it",
          "[unit][sim]") {
  const double k = grey_per_signal();
  sim::WorldConfig c = quiet16();
  c.artefacts.hum_amplitude = 0.03;
  c.artefacts.hum_hz = 50;
  c.artefacts.hum_phase_rad = 0.7;
  // Eq. 2.2: pixel i of line j is scanned at t0 + j t_line + i (t_D + t_d), 360 ns dwell.
  const double t_px = 360e-9 + c.pixel_dead_ns * 1e-9;
  const double t_line = 512 * t_px + c.line_dead_ns * 1e-9;
  const double amp = k * 0.03;
  SECTION("free-running: the configured frequency in scan time") {
    // Start the frame at a time that is not a whole number of mains periods.
    const Noise n = noise_of(c, 0.1234);
    const sim::Truth& tr = n.truth;
    const std::vector<double> r = row_means(n.d);
    std::vector<double> t(r.size());
    // A line's mean samples the hum at its middle pixel's time (the sine is near-linear over
    // the 0.18 ms of one line's pixels).
    for (std::size_t j = 0; j < t.size(); ++j) t[j] = 0.1234 + j * t_line + 255.5 * t_px;
    double best_f = 0, best = 0;
    for (double f = 30; f <= 70; f += 0.25)
      if (std::abs(tone(r, t, f)) > best) best = std::abs(tone(r, t, f)), best_f = f;
    const std::complex<double> z = tone(r, t, 50);
    const double phase = std::arg(z) + M_PI / 2;
    CAPTURE(best_f, std::abs(z), amp, phase, tr.noise.hum_std);
    CHECK(best_f == Approx(50).margin(0.5));
    CHECK(std::abs(z) == Approx(amp).epsilon(0.05));
    CHECK(std::remainder(phase - 0.7, 2 * M_PI) == Approx(0).margin(0.05));
    CHECK(tr.noise.hum_std == Approx(amp / std::sqrt(2.0)).epsilon(0.03));
    CHECK(tr.noise.line_noise_fraction >
          0.5 * (tr.noise.hum_std * tr.noise.hum_std) / (tr.noise.total_std * tr.noise.total_std));
  }
  SECTION("line-locked: every line starts at the same phase") {
    c.artefacts.hum_line_locked = true;
    c.artefacts.hum_phase_rad = M_PI / 2;  // the hum's crest at each line start
    const Noise n = noise_of(c);
    const std::vector<double> r = row_means(n.d);
    double mean = 0;
    for (double v : r) mean += v / static_cast<double>(r.size());
    // Over one line the phase moves on by 2 pi 50 Hz 184 us = 0.058 rad: its mean is
    // amp sin(pi/2 + 0.029) to 1e-4. Line to line nothing changes but the white noise.
    const double white_rm = n.truth.noise.white_std / std::sqrt(512.0);
    CAPTURE(mean, amp, sd_of(r), white_rm);
    // The mean over the frame's pixels carries white noise of sd white_rm / sqrt(512).
    CHECK(mean == Approx(amp * std::cos(0.5 * 511 * 2 * M_PI * 50 * t_px))
                      .margin(3 * white_rm / std::sqrt(512.0)));
    CHECK(sd_of(r) < 1.3 * white_rm);
  }
}

TEST_CASE("detector bandwidth: a causal low-pass along the scan, its smear in the clean twin",
          "[unit][sim]") {
  sim::WorldConfig c = quiet16();
  c.artefacts.bandwidth_hz = 500e3;
  const double t_px = 360e-9;
  const double rho = std::exp(-t_px * 2 * M_PI * 500e3);  // first order: exp(-dt / tau)
  const Noise n = noise_of(c);
  const double along = lag1(n.d, true), across = lag1(n.d, false);
  CAPTURE(rho, along, across, n.truth.noise.scan_correlation);
  CHECK(along == Approx(rho).margin(0.01));
  CHECK(std::abs(across) < 0.01);
  CHECK(n.truth.noise.scan_correlation == Approx(along).margin(0.002));
  // The filtered white noise keeps a / (2 - a) of its variance, a = 1 - rho.
  sim::WorldConfig wide = c;
  wide.artefacts.bandwidth_hz = 0;
  const Noise w = noise_of(wide);
  const double a = 1 - rho;
  CHECK(variance(n.d) / variance(w.d) == Approx(a / (2 - a)).epsilon(0.03));
  CHECK(std::abs(lag1(w.d, true)) < 0.01);
  // The clean twin is the unfiltered clean line through the same filter, settled at its first
  // pixel (grey levels are affine in the signal, and the filter has unit gain at DC).
  double worst = 0;
  for (int y = 0; y < n.clean.rows; ++y) {
    double state = w.clean.at<double>(y, 0);
    for (int x = 0; x < n.clean.cols; ++x) {
      state += a * (w.clean.at<double>(y, x) - state);
      worst = std::max(worst, std::abs(state - n.clean.at<double>(y, x)));
    }
  }
  CHECK(worst < 1.5);                                      // two 16-bit roundings
  CHECK(cv::norm(n.clean, w.clean, cv::NORM_INF) > 1000);  // and the smear is there
}

TEST_CASE("the noise split by source adds up to the noise delivered, clipping included",
          "[unit][sim]") {
  for (int bits : {8, 16}) {
    sim::WorldConfig c;  // default operating point: about 12 % of the pixels saturate
    c.bit_depth = bits;
    c.artefacts = sim::ScanArtefacts::preset("fast_scan_real_detector");
    sim::World w(c);
    acquire(w);
    const sim::Truth::Noise t = w.truth().noise;
    const double parts = t.white_std * t.white_std + t.line_offset_std * t.line_offset_std +
                         t.line_gain_std * t.line_gain_std + t.hum_std * t.hum_std;
    CAPTURE(bits, t.white_std, t.line_offset_std, t.line_gain_std, t.hum_std, t.total_std);
    CHECK(std::sqrt(parts) == Approx(t.total_std).epsilon(0.02));
  }
  // Without artefacts all the noise is white.
  sim::World plain(sim::WorldConfig{});
  acquire(plain);
  const sim::Truth::Noise t = plain.truth().noise;
  CHECK(t.white_std == Approx(t.total_std).epsilon(0.01));
  CHECK(t.line_offset_std == 0.0);
  CHECK(t.hum_std == 0.0);
  CHECK(t.line_noise_fraction < 0.01);
  CHECK(std::abs(t.scan_correlation) < 0.02);
}

TEST_CASE(
    "the artefacts table of the sim config: a preset, then fields overriding it, errors naming the "
    "key and the range",
    "[unit][sim]") {
  using sim::WorldConfig;
  const auto fast = sim::ScanArtefacts::preset("fast_scan_real_detector");
  SECTION("preset and overrides") {
    auto c = WorldConfig::from_toml_string(
        "[artefacts]\npreset = \"fast_scan_real_detector\"\njitter_px_rms = 0.2\n"
        "hum_line_locked = true\n");
    REQUIRE(c);
    CHECK(c->artefacts.jitter_px_rms == 0.2);
    CHECK(c->artefacts.hum_line_locked);
    CHECK(c->artefacts.line_offset_sd == fast.line_offset_sd);
    CHECK(c->artefacts.bandwidth_hz == fast.bandwidth_hz);
    // The image server's [sim] table carries it as [sim.artefacts].
    auto s =
        WorldConfig::from_toml_string("[sim]\nseed = 3\n[sim.artefacts]\nline_gain_sd = 0.01\n");
    REQUIRE(s);
    CHECK(s->artefacts.line_gain_sd == 0.01);
    CHECK(s->artefacts.jitter_px_rms == 0.0);
    // "none" and an absent table are all off.
    auto none = WorldConfig::from_toml_string("[artefacts]\npreset = \"none\"\n");
    REQUIRE(none);
    const sim::ScanArtefacts off;
    for (const sim::ScanArtefacts& a : {none->artefacts, WorldConfig{}.artefacts}) {
      CHECK(a.line_offset_sd == off.line_offset_sd);
      CHECK(a.line_gain_sd == 0.0);
      CHECK(a.jitter_px_rms == 0.0);
      CHECK(a.hum_amplitude == 0.0);
      CHECK(a.bandwidth_hz == 0.0);
    }
  }
  SECTION("errors") {
    auto err = [](const char* text) {
      auto c = WorldConfig::from_toml_string(text);
      REQUIRE_FALSE(c);
      return c.error().message();
    };
    using Catch::Contains;
    CHECK_THAT(err("[artefacts]\nline_noise = 1\n"),
               Contains("artefacts.") && Contains("unknown key 'line_noise'"));
    CHECK_THAT(err("[artefacts]\njitter_px_rms = -0.1\n"),
               Contains("artefacts.jitter_px_rms") && Contains("-0.1") && Contains("[0, 10]"));
    CHECK_THAT(err("[artefacts]\nline_gain_sd = 0.9\n"),
               Contains("artefacts.line_gain_sd") && Contains("0.9") && Contains("[0, 0.5]"));
    CHECK_THAT(err("[artefacts]\nbandwidth_hz = 0.5\n"), Contains("artefacts.bandwidth_hz"));
    CHECK_THAT(err("[artefacts]\nhum_hz = 0\n"), Contains("artefacts.hum_hz"));
    CHECK_THAT(err("[artefacts]\nhum_amplitude = \"big\"\n"),
               Contains("artefacts.hum_amplitude") && Contains("wrong type"));
    CHECK_THAT(err("[artefacts]\npreset = \"slow\"\n"), Contains("artefacts.preset") &&
                                                            Contains("'slow'") &&
                                                            Contains("fast_scan_real_detector"));
    CHECK_THAT(err("artefacts = 3\n"), Contains("artefacts: expected a table"));
    CHECK_THROWS_WITH(sim::ScanArtefacts::preset("fast"), Contains("'fast'") && Contains("none"));
    // validate() catches the same ranges set in code.
    WorldConfig c;
    c.artefacts.line_offset_sd = -1;
    CHECK_THAT(c.validate().message(), Contains("artefacts.line_offset_sd"));
  }
}

TEST_CASE("the fast_scan_real_detector preset at the default operating point", "[unit][sim]") {
  // What the preset was chosen for (docs/simulator.md, "Scan artefacts"): 30-40 % of the noise
  // variance in the lines, 0.3 px RMS jitter, along-scan lag-1 correlation 0.15-0.2. The default
  // world (seed 1), three frames, each against image - clean measured here as well.
  sim::WorldConfig c;
  c.artefacts = sim::ScanArtefacts::preset("fast_scan_real_detector");
  sim::World w(c), tw(twin_of(c));
  for (int f = 0; f < 3; ++f) {
    const cv::Mat d = simtest::to_float(acquire(w)) - simtest::to_float(acquire(tw));
    const sim::Truth::Noise t = w.truth().noise;
    CAPTURE(f, t.line_noise_fraction, t.jitter_px_rms, t.scan_correlation, t.total_std);
    CHECK(t.line_noise_fraction >= 0.30);
    CHECK(t.line_noise_fraction <= 0.40);
    CHECK(t.jitter_px_rms == Approx(0.3).margin(0.03));
    CHECK(t.scan_correlation >= 0.15);
    CHECK(t.scan_correlation <= 0.20);
    CHECK(t.hum_std > 0);
    CHECK(line_fraction(d) == Approx(t.line_noise_fraction).margin(0.002));
    CHECK(lag1(d, true) == Approx(t.scan_correlation).margin(0.002));
    CHECK(std::sqrt(variance(d)) == Approx(t.total_std).epsilon(1e-6));
  }
  // Other specimens of the preset (seeds) differ in brightness, so in shot noise and clipping:
  // the line share spreads over 0.27-0.45 (docs), its mean over seeds 2-7 stays in range.
  double line = 0, corr = 0;
  for (std::uint64_t seed = 2; seed <= 7; ++seed) {
    c.seed = seed;
    sim::World ws(c);
    acquire(ws);
    line += ws.truth().noise.line_noise_fraction / 6;
    corr += ws.truth().noise.scan_correlation / 6;
  }
  CAPTURE(line, corr);
  CHECK(line >= 0.30);
  CHECK(line <= 0.40);
  CHECK(corr >= 0.15);
  CHECK(corr <= 0.20);
}
