// The simulated DAQ (sim::SimDaq) against the World's truth: the signal at the commanded beam
// positions, the scan coils' lag, noise, the board's limits, timeouts and the clock.
#include <catch2/catch.hpp>

#include <chrono>
#include <cmath>
#include <ctime>
#include <thread>

#include "semservo/vision/scan_geometry.hpp"
#include "sim_daq_util.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simdaq::Raster;

namespace {

sim::SimDaqConfig fast_coils() {
  sim::SimDaqConfig c;
  c.coil_tau_ns = 50;
  c.detector_bandwidth_hz = 0;
  return c;
}

cv::Mat scan(const std::shared_ptr<sim::World>& w, const sim::SimDaqConfig& c, const Raster& r,
             cv::Mat* clean = nullptr) {
  sim::SimDaq daq(w, c);
  if (auto st = daq.open()) throw std::runtime_error(st.message());
  const auto ai = simdaq::play(daq, r);
  if (clean) {
    std::vector<float> cl(ai.size());
    REQUIRE(daq.take_clean_ai(cl) == ai.size());
    *clean = simdaq::reduce(r, cl);
  }
  return simdaq::reduce(r, ai);
}

double rms(const cv::Mat& a) {
  const double n = static_cast<double>(a.total());
  return std::sqrt(a.dot(a) / n);
}

}  // namespace

TEST_CASE("SimDaq: with a short coil lag and a settle the signal is the World's frame",
          "[sim][simdaq]") {
  Raster r;
  r.settle = 20;  // 20 us against a 50 ns coil lag
  for (const char* specimen : {"chessboard", "gold_on_carbon"}) {
    CAPTURE(specimen);
    auto cfg = simtest::quiet(specimen);
    auto clean_w = std::make_shared<sim::World>([&] {
      auto c = cfg;
      c.shot_noise = false, c.detector_noise = 0;
      return c;
    }());
    // Noise-free: the same signal, up to the renderer's interpolation of its long texture
    // octaves, which depends on the raster's origin (specimen.cpp renders them on 2-16x coarser
    // grids anchored there; the DAQ's raster starts at its samples' bounding box): measured
    // 0.0034 at most here, against a noise sd of 0.09.
    const cv::Mat ref = simdaq::world_frame(*clean_w, r);
    const cv::Mat daq = scan(clean_w, fast_coils(), r);
    double max_diff = 0;
    cv::minMaxLoc(cv::abs(daq - ref), nullptr, &max_diff);
    CHECK(max_diff < 5e-3);
    CHECK(rms(daq - ref) < 1e-3);
    cv::Scalar sd_ref;
    cv::meanStdDev(ref, cv::noArray(), sd_ref);
    CHECK(sd_ref[0] > 0.02);  // there is structure to agree on

    // With noise: the DAQ's frame scatters about the clean frame as the World's own does.
    auto noisy_w = std::make_shared<sim::World>(cfg);
    const cv::Mat world_noise = simdaq::world_frame(*noisy_w, r) - ref;
    const cv::Mat daq_noise = scan(noisy_w, fast_coils(), r) - ref;
    CHECK(std::abs(cv::mean(daq_noise)[0]) < 2e-3);
    WARN(specimen << ": noise-free max |DAQ - World| " << max_diff << "; noise rms DAQ "
                  << rms(daq_noise) << ", World " << rms(world_noise));
    CHECK(rms(daq_noise) == Approx(rms(world_noise)).epsilon(0.04));
  }
}

TEST_CASE("SimDaq: noise scales with oversampling as shot and detector noise predict",
          "[sim][simdaq]") {
  auto w = simdaq::rig();
  sim::SimDaqConfig c = fast_coils();
  c.keep_clean = true;
  const sim::WorldConfig& wc = w->config();
  const double gain = 0.8, offset = 0.1;  // brightness = contrast = 50
  double rms_k1 = 0;
  for (int k : {1, 4, 16}) {
    CAPTURE(k);
    Raster r;
    r.w = r.h = 128;
    r.settle = 20;
    r.k = k;
    r.period_ns = 500.0 * k;  // AI at 2 MS/s: each AI sample 500 ns
    cv::Mat clean;
    const cv::Mat img = scan(w, c, r, &clean);
    // Predicted variance of a pixel: k AI samples of t = 500 ns averaged, each with
    // var = gain^2 (s / n(t) + sigma_d(t)^2), s the signal, n(t) electrons per unit signal.
    const double t_ns = 500;
    const double n_t = wc.collection_efficiency * 20e-12 * t_ns * 1e-9 / 1.602176634e-19;
    const double sd_det = wc.detector_noise * std::sqrt(1000.0 / t_ns);
    // On the dark squares (level ~0.45): the bright ones (0.86) clip at white.
    double var_pred = 0, var_meas = 0, n = 0;
    for (int j = 0; j < r.h; ++j)
      for (int i = 0; i < r.w; ++i) {
        const double cl = clean.at<double>(j, i), d = img.at<double>(j, i) - cl;
        if (cl > 0.6) continue;
        const double s = (cl - offset) / gain;
        var_pred += gain * gain * (s / n_t + sd_det * sd_det) / k;
        var_meas += d * d, n += 1;
      }
    REQUIRE(n > 1000);
    var_pred /= n;
    const double measured = std::sqrt(var_meas / n);
    CHECK(measured == Approx(std::sqrt(var_pred)).epsilon(0.04));
    if (k == 1)
      rms_k1 = measured;
    else
      CHECK(rms_k1 / measured == Approx(std::sqrt(k)).epsilon(0.06));
  }
}

TEST_CASE("SimDaq: the true SNR of an external frame matches the World's own frame's",
          "[sim][simdaq]") {
  auto w = simdaq::rig();
  sim::SimDaqConfig c = fast_coils();
  c.keep_clean = true;
  Raster r;
  r.settle = 20;
  cv::Mat clean;
  const cv::Mat img = scan(w, c, r, &clean);
  cv::Scalar m, sd;
  cv::meanStdDev(clean, m, sd);
  const double snr_db = 20 * std::log10(sd[0] / rms(img - clean));
  const auto frames = w->truth().frames;
  w->record_external_frame(snr_db);
  CHECK(w->truth().frames == frames + 1);
  CHECK(w->truth().snr_db == Approx(snr_db));
  simdaq::world_frame(*w, r);  // the World's own frame, same dwell and geometry
  WARN("true SNR: external frame " << snr_db << " dB, the World's own " << w->truth().snr_db
                                   << " dB");
  CHECK(snr_db == Approx(w->truth().snr_db).margin(0.5));
}

TEST_CASE("SimDaq: without settle the first columns follow the coils' lag", "[sim][simdaq]") {
  // tau 20 us at 1 us a pixel: the beam, still flying back from the line's end, runs back over
  // the field and then catches up with the ramp. The analytic response of a first-order lag to
  // the AO staircase V_n = n (px): at the start of sample n the beam is at
  // x_n = n - b + (x_0 + b) a^n, a = exp(-T / tau), b = 1 / (1 - a), x_0 = W - b (the previous
  // line's steady end); each AI sample sees it at mid-sample, n + (x_n - n) sqrt(a).
  auto w = simdaq::rig();
  sim::SimDaqConfig c;  // the defaults: tau 20 us, detector 4 MHz
  Raster r;
  r.w = r.h = 512;
  const cv::Mat ref = simdaq::world_frame(*w, r);
  const cv::Mat img = scan(w, c, r);
  vision::EdgeSearch es;
  es.row0 = 16;  // the frame's first line starts from rest
  const auto ref_edges = vision::chessboard_edges_x(ref, es);
  const auto edges = vision::chessboard_edges_x(img, es);
  REQUIRE(ref_edges.size() >= 18);
  const double T = r.period_ns, tau = c.coil_tau_ns, a = std::exp(-T / tau), b = 1 / (1 - a);
  auto beam = [&](double n) {  // continuous in n (the closed form holds between samples)
    const double x = n - b + (r.w - b + b) * std::pow(a, n);
    return n + (x - n) * std::sqrt(a);
  };
  // The beam turns where its speed is zero; after that it moves on monotonically.
  double n_turn = 0;
  while (beam(n_turn + 0.01) < beam(n_turn)) n_turn += 0.01;
  int compressed = 0, checked = 0;
  for (const auto& e : ref_edges) {
    const double X = e.pos_px;  // the World's pixel i samples position i
    if (X < beam(n_turn) + 2) continue;
    // Predicted column: beam(n) = X, by bisection on the monotone part.
    double lo = n_turn, hi = r.w + 40.0;
    for (int it = 0; it < 60; ++it) (beam(0.5 * (lo + hi)) < X ? lo : hi) = 0.5 * (lo + hi);
    const double predicted = 0.5 * (lo + hi);
    if (predicted > r.w - 1) continue;
    double best = 1e9;
    for (const auto& f : edges)
      if (std::abs(f.pos_px - predicted) < std::abs(best)) best = f.pos_px - predicted;
    CAPTURE(X, predicted, best);
    if (predicted < n_turn + 6) continue;  // the beam still crawls: the edge spreads out
    ++checked;
    CHECK(std::abs(best) < 0.15);
    // Compressed: far from the steady lag the later columns show (b - 0.5 px here).
    const double steady = X + b - 0.5;
    if (steady - predicted > 1.0) ++compressed;
  }
  CHECK(checked >= 15);
  CHECK(compressed >= 2);
}

TEST_CASE("SimDaq: prepare refuses what the board cannot do, naming the limit", "[sim][simdaq]") {
  auto w = simdaq::rig();
  sim::SimDaq daq(w);
  hw::DaqStreamConfig want;
  CHECK(daq.prepare(want).error().message().find("before open") != std::string::npos);
  REQUIRE(!daq.open());
  auto refused = [&](hw::DaqStreamConfig s, const char* names) {
    auto r = daq.prepare(s);
    REQUIRE(!r);
    CHECK_THAT(r.error().message(), Catch::Contains(names));
  };
  want.ao_period_ns = 400;
  refused(want, "shorter than the board's minimum 500 ns");
  want.ao_period_ns = 1000, want.ai_per_ao = 4;
  refused(want, "the shortest AO period at ai_per_ao 4 is 2000 ns");
  want.ai_per_ao = 1, want.ai_channels = {0, 1};
  refused(want, "AI channels must be [0]");
  want.ai_channels = {0}, want.ao_channels = {1, 0};
  refused(want, "AO channels must be [0, 1]");
  want.ao_channels = {0, 1}, want.ao_range = {-12, 12};
  refused(want, "AO range -12..12 V is not inside the board's -10..10 V");
  want.ao_range = {-10, 10}, want.ai_range = {0, 11};
  refused(want, "AI range 0..11 V");
  want.ai_range = {-10, 10}, want.ao_period_ns = 1003;
  auto ok = daq.prepare(want);
  REQUIRE(ok);
  CHECK(ok->ao_period_ns == 1000);  // the 10 ns quantum
  want.ao_period_ns = 2004, want.ai_per_ao = 4;
  ok = daq.prepare(want);
  REQUIRE(ok);
  CHECK(ok->ao_period_ns == 2000);  // AI 500 ns, AO four of them
  const std::vector<float> big(daq.capabilities().buffer_samples + 2, 0.0f);
  CHECK_THAT(daq.start(big).message(), Catch::Contains("exceeds the AO buffer"));
  const std::vector<float> outside{0.0f, 10.5f};
  CHECK_THAT(daq.start(outside).message(), Catch::Contains("AO value 10.5 V is outside"));
  CHECK_THAT(sim::SimDaqConfig{.coil_tau_ns = -1}.validate().message(),
             Catch::Contains("coil_tau_ns"));
}

TEST_CASE("SimDaq: a stuck stream times out, never hangs", "[sim][simdaq]") {
  auto w = simdaq::rig();
  sim::SimDaqConfig c;
  c.buffer_samples = 2000;
  sim::SimDaq daq(w, c);
  REQUIRE(!daq.open());
  hw::DaqStreamConfig want;
  REQUIRE(daq.prepare(want));
  const std::vector<float> line(2 * 500, 0.0f);
  REQUIRE(!daq.start(line));
  using std::chrono::milliseconds;
  auto timed = [](auto&& f) {
    const auto t0 = std::chrono::steady_clock::now();
    auto st = f();
    return std::pair{st, std::chrono::steady_clock::now() - t0};
  };
  SECTION("the reader waits for AO that never comes") {
    std::vector<float> ai(800);
    auto [st, dt] = timed([&] { return daq.read_ai(ai, milliseconds(150)); });
    CHECK(st.code == core::Errc::timeout);
    CHECK_THAT(st.message(), Catch::Contains("only 500 of 800 AI values within 150 ms"));
    CHECK(dt < milliseconds(1500));
  }
  SECTION("the writer waits for a reader that never reads") {
    const std::vector<float> more(2 * 1000, 0.0f);
    auto [st, dt] = timed([&] { return daq.write_ao(more, milliseconds(150)); });
    CHECK(st.code == core::Errc::timeout);
    CHECK_THAT(st.message(), Catch::Contains("AO buffer of 2000 samples still full"));
    CHECK(dt < milliseconds(1500));
  }
  SECTION("stop wakes a reader on another thread") {
    core::Status st;
    std::thread reader([&] {
      std::vector<float> ai(800);
      st = daq.read_ai(ai, milliseconds(20000));
    });
    std::this_thread::sleep_for(milliseconds(50));
    daq.stop();
    reader.join();
    CHECK(st.code == core::Errc::cancelled);
  }
}

TEST_CASE("SimDaq: the World's clock follows the samples and truth answers", "[sim][simdaq]") {
  SECTION("virtual clock") {
    auto w = simdaq::rig();
    const auto stage = w->truth().stage_um;
    const std::int64_t t0 = w->now_ns();
    Raster r;
    r.w = r.h = 64;
    r.settle = 16;
    r.period_ns = 2000;
    scan(w, fast_coils(), r);
    const double expected = static_cast<double>(r.total_samples()) * r.period_ns;
    CHECK(static_cast<double>(w->now_ns() - t0) == Approx(expected).margin(20));
    const sim::Truth t = w->truth();
    CHECK(t.time_s == Approx(w->now_ns() * 1e-9));
    for (int a = 0; a < 3; ++a) CHECK(t.stage_um[a] == Approx(stage[a]).margin(1e-3));
  }
  SECTION("real time: the stream takes its duration") {
    auto cfg = simtest::quiet("chessboard");
    cfg.real_time = true;
    auto w = std::make_shared<sim::World>(cfg);
    Raster r;
    r.w = r.h = 100;  // 10,000 samples of 2 us: 20 ms
    r.period_ns = 2000;
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t w0 = w->now_ns();
    scan(w, fast_coils(), r);
    const auto wall = std::chrono::steady_clock::now() - t0;
    CHECK(wall >= std::chrono::milliseconds(19));
    CHECK(w->now_ns() - w0 >= 19'000'000);
  }
}

TEST_CASE("SimDaq: cost per sample (not a timed test)", "[.bench]") {
  auto w = simdaq::rig();
  Raster r;
  r.w = r.h = 512;
  const auto c0 = std::clock();
  scan(w, sim::SimDaqConfig{}, r);
  const auto c1 = std::clock();
  simdaq::world_frame(*w, r);
  const auto c2 = std::clock();
  const double cpu_s = static_cast<double>(c1 - c0) / CLOCKS_PER_SEC;
  WARN("512 x 512 through the sim DAQ: "
       << cpu_s * 1e3 << " ms CPU, " << r.total_samples() / cpu_s / 1e6 << " MS/s; "
       << "World::acquire: " << static_cast<double>(c2 - c1) / CLOCKS_PER_SEC * 1e3 << " ms CPU");
}
