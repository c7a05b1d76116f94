#include <catch2/catch.hpp>

#include <cmath>
#include <random>
#include <stdexcept>

#include "semservo/vision/quality_monitor.hpp"
#include "synthetic.hpp"

using namespace semservo::vision;

namespace {

/// Filament warm-up like thesis fig. 3.17: a rise, a dip, then settling towards `final_db`,
/// with Gaussian scatter and occasional spikes. Returns samples every `dt_s` for `duration_s`.
std::vector<SnrSample> warm_up_series(double duration_s, double dt_s, double final_db, double tau_s,
                                      std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> scatter(0.0, 0.3);
  std::uniform_real_distribution<double> u(0, 1);
  std::vector<SnrSample> s;
  std::uint64_t seq = 0;
  for (double t = 0; t <= duration_s; t += dt_s) {
    double v = final_db - 6 * std::exp(-t / tau_s) -
               2.0 * std::exp(-std::pow((t - 0.4 * tau_s) / (0.2 * tau_s), 2));
    v += scatter(rng);
    if (u(rng) < 0.03) v += (u(rng) < 0.5 ? -5 : 5);  // spikes
    s.push_back({100.0 + t, v, seq++});
  }
  return s;
}

FrameQuality quality(double snr_db, double t_s = 0, std::uint64_t seq = 1) {
  FrameQuality q;
  q.sequence = seq;
  q.t_s = t_s;
  q.snr.snr_db = snr_db;
  q.snr.method = "highpass";
  q.normalized_variance = 1.0;
  return q;
}

}  // namespace

TEST_CASE("settling time after filament switch-on is found within a few samples",
          "[unit][quality_monitor]") {
  // Settles (within 0.5 dB of the final level) when 6 exp(-t/tau) < 0.5: t = tau ln 12.
  for (double tau : {150.0, 300.0}) {
    const auto s = warm_up_series(3300, 10, 18.0, tau, 7 + int(tau));
    SettlingOptions o;
    const auto r = detect_settling(s, o, 100.0);
    const double expected = tau * std::log(12.0);
    INFO("tau " << tau << ": " << r.reason);
    CHECK(r.settled);
    CHECK(r.stable_snr_db == Approx(18.0).margin(0.2));
    CHECK(std::abs(r.settling_time_s - expected) < 0.15 * expected);
    CHECK(r.residual_std_db == Approx(0.3).margin(0.15));
    CHECK(r.fitted_db.size() == s.size());
  }
}

TEST_CASE("a series that is still rising is not settled", "[unit][quality_monitor]") {
  std::vector<SnrSample> s;
  for (int i = 0; i < 60; ++i) s.push_back({double(i) * 10, 10 + 0.02 * i * 10, std::uint64_t(i)});
  const auto r = detect_settling(s, SettlingOptions{});
  CHECK_FALSE(r.settled);
  CHECK_THAT(r.reason, Catch::Contains("still changing"));
  CHECK(r.tail_slope_db_per_s == Approx(0.02).margin(1e-6));
  // Too few samples: no verdict, with a reason.
  s.resize(5);
  const auto few = detect_settling(s, SettlingOptions{});
  CHECK_FALSE(few.settled);
  CHECK_THAT(few.reason, Catch::Contains("only 5"));
  // Unsorted input is a caller error.
  std::swap(s[1], s[3]);
  SettlingOptions o;
  o.min_samples = 3;
  CHECK_THROWS_AS(detect_settling(s, o), std::invalid_argument);
}

TEST_CASE("the gate says yes or no with a reason", "[unit][quality_monitor]") {
  QualityGateConfig c;
  c.min_snr_db = 12;
  const auto low = evaluate_gate(quality(9.84), c);
  CHECK_FALSE(low.ok);
  CHECK(low.reason == "SNR 9.8 dB below the 12 dB floor");
  const auto good = evaluate_gate(quality(18.31), c);
  CHECK(good.ok);
  CHECK(good.reason == "SNR 18.3 dB meets the 12 dB floor");
  c.max_age_s = 5;
  const auto stale = evaluate_gate(quality(18, 10.0, 42), c, nullptr, 17.2);
  CHECK_FALSE(stale.ok);
  CHECK(stale.reason == "frame 42 is 7.2 s old (limit 5 s)");
  CHECK(evaluate_gate(quality(18, 10.0, 42), c, nullptr, 12.0).ok);
  c.max_age_s.reset();
  c.min_normalized_variance = 2.0;
  CHECK_THAT(evaluate_gate(quality(18), c).reason, Catch::Contains("sharpness"));
  c.min_normalized_variance.reset();
  c.require_settled = true;
  CHECK(evaluate_gate(quality(18), c).reason == "filament settling unknown");
  SettlingResult not_yet;
  not_yet.reason = "SNR still changing: trend +1.00 dB over the last 100 s";
  CHECK_THAT(evaluate_gate(quality(18), c, &not_yet).reason,
             Catch::StartsWith("filament not settled: SNR still changing"));
  CHECK_FALSE(evaluate_gate(quality(std::nan("")), c).ok);
}

TEST_CASE("the monitor estimates every frame and gates on the latest", "[unit][quality_monitor]") {
  QualityMonitorConfig cfg;
  cfg.gate.min_snr_db = 12;
  cfg.history_capacity = 4;
  QualityMonitor m(cfg);
  CHECK_FALSE(m.gate().ok);
  CHECK(m.gate().reason == "no frame has been analysed yet");
  const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.0, 31);
  const double s = semservo::test::std_of(clean);
  int seq = 0;
  for (double target : {6.0, 9.0, 20.0, 25.0, 16.0}) {
    semservo::core::Frame f;
    f.header.sequence = std::uint64_t(++seq);
    f.header.scan_end_ns = std::int64_t(seq) * 500'000'000;
    f.image = semservo::test::add_noise(clean, s / std::pow(10, target / 20), seq, CV_8U);
    const auto& q = m.add_frame(f);
    CHECK(q.snr.snr_db == Approx(target).margin(0.5));
    CHECK(q.t_s == Approx(0.5 * seq));
    CHECK(q.normalized_variance > 0);
    const auto d = m.gate();
    CHECK(d.ok == (target >= 12));
  }
  CHECK(m.history().size() == 4);  // capacity
  CHECK(m.latest()->sequence == 5);
  // Pure noise (beam blanked, detector on) is refused.
  semservo::core::Frame noise;
  noise.header.sequence = 6;
  noise.header.scan_end_ns = 4'000'000'000;
  noise.image = cv::Mat1b(256, 256);
  cv::RNG rng(3);
  rng.fill(noise.image, cv::RNG::NORMAL, 100, 15);
  m.add_frame(noise);
  const auto d = m.gate();
  CHECK_FALSE(d.ok);
  CHECK_THAT(d.reason, Catch::Contains("below the 12 dB floor"));
  // Frames out of time order and unusable images are errors, not silent entries.
  semservo::core::Frame old = noise;
  old.header.scan_end_ns = 1;
  CHECK_THROWS_AS(m.add_frame(old), std::invalid_argument);
  semservo::core::Frame empty;
  empty.header.scan_end_ns = 5'000'000'000;
  CHECK_THROWS_WITH(m.add_frame(empty), Catch::Contains("empty image"));
}

TEST_CASE("the monitor's settling verdict feeds the gate", "[unit][quality_monitor]") {
  QualityMonitorConfig cfg;
  cfg.gate.require_settled = true;
  QualityMonitor m(cfg);
  const auto s = warm_up_series(3000, 10, 18.0, 200, 99);
  m.mark_filament_on(100.0);
  for (std::size_t i = 0; i < 40; ++i) m.add(quality(s[i].snr_db, s[i].t_s, s[i].sequence));
  // 400 s in, still warming up: refused even if one frame happens to be good.
  CHECK_FALSE(m.gate().ok);
  for (std::size_t i = 40; i < s.size(); ++i) m.add(quality(s[i].snr_db, s[i].t_s, s[i].sequence));
  const auto r = m.settling();
  CHECK(r.settled);
  CHECK(r.settling_time_s == Approx(200 * std::log(12.0)).epsilon(0.15));
  if (m.latest()->snr.snr_db >= 12) CHECK(m.gate().ok);
}

TEST_CASE("the gate refuses frames whose scan-line jitter is above max_jitter_px",
          "[unit][quality_monitor][jitter]") {
  QualityGateConfig c;
  c.min_snr_db = 12;
  FrameQuality q = quality(18.31, 0, 7);
  q.snr.jitter_px = 0.42;
  // Unset: no jitter check, whatever the frame's jitter.
  CHECK(evaluate_gate(q, c).ok);
  CHECK(evaluate_gate(q, c).reason == "SNR 18.3 dB meets the 12 dB floor");
  c.max_jitter_px = 0.3;
  const auto refused = evaluate_gate(q, c);
  CHECK_FALSE(refused.ok);
  CHECK(refused.jitter_px == 0.42);
  CHECK(refused.reason == "scan-line jitter 0.42 px RMS above the 0.3 px limit");
  q.snr.jitter_px = 0.29;
  const auto accepted = evaluate_gate(q, c);
  CHECK(accepted.ok);
  CHECK(accepted.jitter_px == 0.29);
  CHECK(accepted.reason ==
        "SNR 18.3 dB meets the 12 dB floor, scan-line jitter 0.29 px within the 0.3 px limit");
  q.snr.jitter_px = 0.3;  // at the limit: accepted
  CHECK(evaluate_gate(q, c).ok);
  q.snr.jitter_px =
      std::nan("");  // an estimate that is not a number is no evidence of a good frame
  CHECK_FALSE(evaluate_gate(q, c).ok);
  // The SNR floor is still asked first, and says so.
  q.snr.jitter_px = 0.5;
  q.snr.snr_db = 9.84;
  CHECK(evaluate_gate(q, c).reason == "SNR 9.8 dB below the 12 dB floor");
  // A limit of 0 refuses any measured jitter, accepts none measured.
  c.max_jitter_px = 0;
  q.snr.snr_db = 18;
  q.snr.jitter_px = 0.01;
  CHECK_FALSE(evaluate_gate(q, c).ok);
  q.snr.jitter_px = 0;
  CHECK(evaluate_gate(q, c).ok);
}

TEST_CASE("an impossible max_jitter_px is refused with the value",
          "[unit][quality_monitor][jitter]") {
  for (double bad : {-0.1, std::nan(""), double(INFINITY)}) {
    QualityGateConfig c;
    c.max_jitter_px = bad;
    INFO(bad);
    CHECK_THROWS_WITH(evaluate_gate(quality(18), c),
                      Catch::Contains("max_jitter_px") && Catch::Contains(">= 0"));
    QualityMonitorConfig mc;
    mc.gate = c;
    CHECK_THROWS_AS(QualityMonitor(mc), std::invalid_argument);
  }
  CHECK_THROWS_WITH(check_max_jitter_px(-2), Catch::Contains("got -2"));
  CHECK_NOTHROW(check_max_jitter_px(std::nullopt));
  CHECK_NOTHROW(check_max_jitter_px(0.0));
}

TEST_CASE("the monitor's series and history carry the noise structure",
          "[unit][quality_monitor][jitter]") {
  QualityMonitorConfig cfg;
  cfg.gate.min_snr_db = 12;
  cfg.gate.max_jitter_px = 0.25;
  QualityMonitor m(cfg);
  for (int i = 0; i < 3; ++i) {
    FrameQuality q = quality(18, i, std::uint64_t(i + 1));
    q.snr.white_noise_std = 2.0 + i;
    q.snr.line_noise_fraction = 0.1 * i;
    q.snr.scan_correlation = 0.05 * i;
    q.snr.jitter_px = 0.2 * i;
    m.add(q);
  }
  const auto s = m.series();
  REQUIRE(s.size() == 3);
  for (int i = 0; i < 3; ++i) {
    CHECK(s[i].white_noise_std == 2.0 + i);
    CHECK(s[i].line_noise_fraction == 0.1 * i);
    CHECK(s[i].scan_correlation == 0.05 * i);
    CHECK(s[i].jitter_px == 0.2 * i);
  }
  CHECK(m.history().back().snr.jitter_px == 0.4);
  // The same numbers by name, as reports print them.
  const auto fields = snr_fields(m.history().back().snr);
  REQUIRE(fields.size() == 7);
  CHECK(fields[0] == std::pair<std::string, double>{"snr_db", 18});
  CHECK(fields[3] == std::pair<std::string, double>{"white_noise_std", 4.0});
  CHECK(fields[6] == std::pair<std::string, double>{"jitter_px", 0.4});
  const auto d = m.gate();  // on the latest: 0.4 px
  CHECK_FALSE(d.ok);
  CHECK_THAT(d.reason, Catch::Contains("jitter 0.40 px") && Catch::Contains("0.25 px limit"));
}
