// The external scan's calibration (vision/scan_geometry) against the simulator's truth: the
// field of view and the deflection volts from the chessboard rig, the coil time constant from
// the line-start distortion, and the settle time it gives, which leaves <= 0.1 px of geometry
// error across the line.
#include <catch2/catch.hpp>

#include <cmath>
#include <stdexcept>

#include "semservo/vision/scan_geometry.hpp"
#include "sim_daq_util.hpp"

using namespace semservo;
using simdaq::Raster;

namespace {

constexpr double kPitchUm = 5;

cv::Mat scan(const std::shared_ptr<sim::World>& w, const sim::SimDaqConfig& c, const Raster& r) {
  sim::SimDaq daq(w, c);
  if (auto st = daq.open()) throw std::runtime_error(st.message());
  return simdaq::reduce(r, simdaq::play(daq, r));
}

std::vector<double> positions(const std::vector<vision::EdgeLine>& edges) {
  std::vector<double> p;
  for (const auto& e : edges) p.push_back(e.pos_px);
  return p;
}

vision::EdgeSearch below_first_lines() {
  vision::EdgeSearch s;
  s.row0 = 16;  // the frame's first line starts from rest, not from a line's end
  return s;
}

}  // namespace

TEST_CASE("scan geometry: the pure parts against their closed forms", "[vision][scan_geometry]") {
  SECTION("grid fit with a missing edge and a stray one") {
    std::vector<double> x;
    for (int n = 0; n < 12; ++n)
      if (n != 4) x.push_back(3.25 + 23.5 * n);
    x.push_back(3.25 + 23.5 * 6.5);  // off the grid
    const auto fit = vision::fit_pitch(x);
    CHECK(fit.spacing_px == Approx(23.5).epsilon(1e-9));
    CHECK(fit.edges == 11);
    CHECK_THROWS_WITH(vision::fit_pitch({1.0, 2.0}), Catch::Contains("at least 3"));
  }
  SECTION("lag model: no lag is the nominal raster, a long run-up leaves the steady lag") {
    vision::LineScan line{512, 0, 1000, 1};
    const auto none = vision::lagged_pixel_positions(line, 0);
    CHECK(none[100] == 100);
    line.settle = 800;
    const double tau = 20'000, a = std::exp(-1000 / tau);
    // Steady state of the staircase n: x_n = n - 1 / (1 - a), seen mid-sample: lag sqrt(a)/(1-a)
    const auto p = vision::lagged_pixel_positions(line, tau);
    for (int c : {0, 100, 511}) CHECK(c - p[c] == Approx(std::sqrt(a) / (1 - a)).epsilon(1e-9));
    // A hold on the first pixel instead: the ramp starts from rest, x_n = n - b (1 - a^n),
    // b = 1 / (1 - a), so the first pixels lag by b sqrt(a) (1 - a^n), compressed.
    line.run_up = false;
    const auto h = vision::lagged_pixel_positions(line, tau);
    for (int c : {0, 10, 100, 511})
      CHECK(c - h[c] == Approx(std::sqrt(a) / (1 - a) * (1 - std::pow(a, c))).margin(1e-6));
  }
  SECTION("settle: the first n with (width - 1 + n) exp(-n T / tau) <= 0.05 px") {
    const int n = vision::settle_samples_for(20'000, 1000, 512, 0.05);
    auto err = [](int k) { return (511.0 + k) * std::exp(-k / 20.0); };
    CHECK(err(n) <= 0.05);
    CHECK(err(n - 1) > 0.05);
    CHECK(vision::settle_samples_for(0, 1000, 512) == 0);
    CHECK_THROWS_WITH(vision::settle_samples_for(1, 0, 512), Catch::Contains("period_ns"));
  }
  SECTION("bad images") {
    CHECK_THROWS_WITH(vision::chessboard_edges_x(cv::Mat()), Catch::Contains("one channel"));
    CHECK_THROWS_WITH(vision::chessboard_edges_x(cv::Mat(8, 8, CV_8UC3)),
                      Catch::Contains("one channel"));
  }
}

TEST_CASE("scan calibration: field of view and deflection volts from the rig's pitch",
          "[sim][simdaq][scan_geometry]") {
  auto w = simdaq::rig();
  Raster r;
  r.w = r.h = 512;
  // The rig's pitch, confirmed on the World's own frame: its pixel size is the truth's.
  const cv::Mat own = simdaq::world_frame(*w, r);
  const double truth_px_um = w->truth().pixel_size_nm * 1e-3;
  const double field_um = r.w * truth_px_um;  // the field at this magnification
  CHECK(vision::pixel_size_um(vision::chessboard_edges_x(own), kPitchUm) ==
        Approx(truth_px_um).epsilon(0.002));
  CHECK(vision::pixel_size_um(vision::chessboard_edges_y(own), kPitchUm) ==
        Approx(truth_px_um).epsilon(0.002));

  // An instrument whose true field volts are not the default: the default waveform (4.85 V)
  // overscans, and the pitch tells by how much.
  sim::SimDaqConfig c;
  c.half_x_v = 4.0, c.half_y_v = 4.4;
  r.settle = 200;  // run-up: > settle_samples_for(20 us) = 191
  const cv::Mat img = scan(w, c, r);
  const double px_x =
      vision::pixel_size_um(vision::chessboard_edges_x(img, below_first_lines()), kPitchUm);
  const double px_y = vision::pixel_size_um(vision::chessboard_edges_y(img), kPitchUm);
  const double half_x = vision::calibrated_half_v(r.half_v, r.w, px_x, field_um);
  const double half_y = vision::calibrated_half_v(r.half_v, r.h, px_y, field_um);
  CAPTURE(px_x, px_y, half_x, half_y);
  WARN("field volts: measured half " << half_x << " V, " << half_y << " V (true " << c.half_x_v
                                     << ", " << c.half_y_v << "); pixel " << px_x << ", " << px_y
                                     << " um");
  CHECK(half_x == Approx(c.half_x_v).epsilon(0.003));
  CHECK(half_y == Approx(c.half_y_v).epsilon(0.003));
  CHECK_THROWS_WITH(vision::calibrated_half_v(4.85, 512, 0, field_um), Catch::Contains("> 0"));
}

TEST_CASE("scan calibration: coil lag from the line start, the settle it gives, the geometry",
          "[sim][simdaq][scan_geometry]") {
  for (double tau_true : {20'000.0, 8'000.0}) {
    CAPTURE(tau_true);
    auto w = simdaq::rig();
    sim::SimDaqConfig c;
    c.coil_tau_ns = tau_true;
    Raster r;
    r.w = r.h = 512;
    // No lag, no noise: the specimen's true columns.
    const cv::Mat own = simdaq::world_frame(*simdaq::rig(false), r);
    // (b) two scans: a long run-up (the reference) and none (the line start distorted).
    Raster ref = r, fast = r;
    ref.settle = 200;
    const auto ref_edges =
        positions(vision::chessboard_edges_x(scan(w, c, ref), below_first_lines()));
    const auto fast_edges =
        positions(vision::chessboard_edges_x(scan(w, c, fast), below_first_lines()));
    const auto fit = vision::fit_coil_tau(ref_edges, {r.w, ref.settle, r.period_ns, 1}, fast_edges,
                                          {r.w, 0, r.period_ns, 1});
    CAPTURE(fit.tau_ns, fit.rms_px, fit.edges);
    CHECK(fit.tau_ns == Approx(tau_true).epsilon(0.03));
    CHECK(fit.edges >= 15);
    // (c) the settle from the fitted tau, then the geometry across the line against the truth.
    Raster chosen = r;
    chosen.settle = vision::settle_samples_for(fit.tau_ns, r.period_ns, r.w, 0.05);
    CHECK(chosen.settle <= ref.settle);  // the reference run-up was long enough
    const auto truth_edges = positions(vision::chessboard_edges_x(own, below_first_lines()));
    auto geometry_error = [&](const Raster& s) {
      const auto edges = positions(vision::chessboard_edges_x(scan(w, c, s), below_first_lines()));
      // Each true edge's column offset in the scan, after the line's uniform lag (a shift of
      // the whole image, tau / T px, which the field's centre volts absorb).
      const auto model = vision::lagged_pixel_positions({s.w, s.settle, s.period_ns, 1}, tau_true);
      const double lag = 300 - model[300];
      double worst = 0;
      int n = 0;
      for (double x : truth_edges) {
        double best = 1e9;
        for (double e : edges)
          if (std::abs(e - x - lag) < std::abs(best)) best = e - x - lag;
        if (std::abs(best) > 5) continue;  // not seen (folded over by the flyback)
        worst = std::max(worst, std::abs(best)), ++n;
      }
      CHECK(n >= 18);
      return worst;
    };
    const double err_chosen = geometry_error(chosen);
    const double err_none = geometry_error(fast);
    CAPTURE(chosen.settle, err_chosen, err_none);
    CHECK(err_chosen <= 0.1);
    CHECK(err_none > 3 * 0.1);
    WARN("tau " << tau_true << " ns: fitted " << fit.tau_ns << " ns (rms " << fit.rms_px << " px, "
                << fit.edges << " edges), settle " << chosen.settle << " samples, geometry error "
                << err_chosen << " px (no settle: " << err_none << " px)");
  }
}

TEST_CASE("scan calibration: a settle that holds on the first pixel leaves the ramp's start lag",
          "[sim][simdaq][scan_geometry]") {
  // scan::ScanPlan's settle holds the beam on the line's first pixel: the beam is settled
  // there, but then starts the ramp from rest and lags into it by tau / T px (20 px here), so
  // the first columns stay compressed however long the hold; the lag model with run_up = false
  // predicts every edge.
  auto w = simdaq::rig();
  sim::SimDaqConfig c;
  Raster r;
  r.w = r.h = 512;
  const auto truth = positions(
      vision::chessboard_edges_x(simdaq::world_frame(*simdaq::rig(false), r), below_first_lines()));
  // The hand-made raster's run-up replaced by a hold: the settle samples repeat pixel 0.
  Raster hold = r;
  hold.settle = 200;
  sim::SimDaq daq(w, c);
  REQUIRE(!daq.open());
  std::vector<float> xy = simdaq::waveform(hold);
  for (int j = 0; j < hold.h; ++j)
    for (int s = 0; s < hold.settle; ++s)
      xy[2 * (static_cast<std::size_t>(j) * hold.line_samples() + static_cast<std::size_t>(s))] =
          static_cast<float>(hold.x_v(0));
  hw::DaqStreamConfig want;
  want.ao_period_ns = hold.period_ns;
  want.ao_samples = hold.total_samples();
  REQUIRE(daq.prepare(want));
  std::vector<float> ai(hold.total_samples());
  REQUIRE(!daq.start(xy));
  REQUIRE(!daq.read_ai(ai, std::chrono::milliseconds(20000)));
  const auto edges =
      positions(vision::chessboard_edges_x(simdaq::reduce(hold, ai), below_first_lines()));
  const auto model =
      vision::lagged_pixel_positions({r.w, hold.settle, r.period_ns, 1, false}, c.coil_tau_ns);
  const double lag = 300 - model[300];
  int compressed = 0, n = 0;
  for (double x : truth) {
    int i = 0;
    while (i + 2 < r.w && model[i + 1] < x) ++i;
    const double predicted = i + (x - model[i]) / (model[i + 1] - model[i]);
    if (predicted < 1 || predicted > r.w - 2) continue;
    double best = 1e9;
    for (double e : edges)
      if (std::abs(e - predicted) < std::abs(best)) best = e - predicted;
    CAPTURE(x, predicted, best);
    CHECK(std::abs(best) < 0.15);
    ++n;
    if (x + lag - predicted > 1.0) ++compressed;
  }
  CHECK(n >= 18);
  CHECK(compressed >= 2);
}
