// The scan plan against the geometry and timing it promises: pixel centres on the DISS5 raster,
// rotation about the field centre, beam shift, serpentine, settle counts as Odemis counts them,
// blocks of whole lines, and a clear refusal of every impossible value.
#include <catch2/catch.hpp>
#include <cmath>
#include <string>

#include "scan_rig.hpp"

using namespace semservo::scan;
using namespace semservo::scan::test;
using Catch::Matchers::Contains;

namespace {

ScanPlan plan(const ScanSettings& s, FieldVolts f = {}, DaqTiming d = fast_daq()) {
  auto p = ScanPlan::make(s, f, kWide, d);
  INFO((p.ok() ? std::string() : p.error().message()));
  REQUIRE(p.ok());
  return *p;
}

std::string refusal(const ScanSettings& s, FieldVolts f = {}, DaqTiming d = fast_daq(),
                    std::array<SafeRange, 2> safe = kWide) {
  auto p = ScanPlan::make(s, f, safe, d);
  REQUIRE_FALSE(p.ok());
  return p.error().message();
}

/// Checks every pixel of every line pass of the frame waveform against expected_field, and the
/// settle samples against the first point of their pass.
void check_geometry(const ScanPlan& p, double tol) {
  const ScanSettings& s = p.settings();
  const std::vector<float> w = frame_waveform(p);
  REQUIRE(w.size() == 2 * p.frame_ao_samples());
  std::size_t k = static_cast<std::size_t>(p.frame_settle_samples());
  const auto at = [&](std::size_t i) { return p.volts_to_field(w[2 * i], w[2 * i + 1]); };
  const auto near = [&](std::array<double, 2> got, std::array<double, 2> want) {
    return std::abs(got[0] - want[0]) < tol && std::abs(got[1] - want[1]) < tol;
  };
  // A hold settle repeats the pass's first pixel; a run-up continues its ramp before it.
  const int n = p.out_width(), S = p.settle_samples();
  const auto settle_col = [&](bool rev, int i) {
    if (!s.settle_run_up) return rev ? n - 1 : 0;
    return rev ? n - 1 + S - i : i - S;
  };
  for (std::size_t i = 0; i < k; ++i)
    REQUIRE(near(at(i), expected_field(s, settle_col(false, 0), 0)));
  for (int line = 0; line < p.out_height(); ++line)
    for (int r = 0; r < s.line_repeat; ++r) {
      const bool rev = p.reversed(line, r);
      for (int i = 0; i < S; ++i, ++k)
        REQUIRE(near(at(k), expected_field(s, settle_col(rev, i), line)));
      for (int j = 0; j < p.out_width(); ++j, ++k) {
        const int col = rev ? p.out_width() - 1 - j : j;
        INFO("line " << line << " pass " << r << " col " << col);
        REQUIRE(near(at(k), expected_field(s, col, line)));
      }
    }
  REQUIRE(k == p.frame_ao_samples());
}

}  // namespace

TEST_CASE("pixel centres sit at the centres of the raster cells, over the full field",
          "[unit][scan]") {
  ScanSettings s;
  s.area.width = s.area.height = 8;
  FieldVolts f{0.5, -0.25, 4, 2};
  const ScanPlan p = plan(s, f);
  CHECK(p.out_width() == 8);
  CHECK(p.out_height() == 8);
  // Odemis' (n-1)/n fix: the first and last pixels sit half a pixel inside the field edges.
  const auto first = p.pixel_v(0, 0), last = p.pixel_v(7, 7);
  CHECK(first[0] == Approx(0.5 - 4 * 7.0 / 8).margin(1e-6));
  CHECK(first[1] == Approx(-0.25 - 2 * 7.0 / 8).margin(1e-6));
  CHECK(last[0] == Approx(0.5 + 4 * 7.0 / 8).margin(1e-6));
  CHECK(last[1] == Approx(-0.25 + 2 * 7.0 / 8).margin(1e-6));
  CHECK(p.park_v() == first);
  check_geometry(p, 1e-6);
}

TEST_CASE("the scan area follows the DISS5 offset, rep and step on a large raster",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {16384, 12000, 1000, 3000, 40, 30, 17, 5};
  const ScanPlan p = plan(s);
  CHECK(p.out_width() == 40);
  CHECK(p.out_height() == 30);
  check_geometry(p, 1e-6);
  SECTION("rep 0 runs to the raster edge") {
    s.area = {1024, 512, 100, 10, 0, 0, 3, 2};
    const ScanPlan q = plan(s);
    CHECK(q.out_width() == (1024 - 100) / 3);
    CHECK(q.out_height() == (512 - 10) / 2);
    check_geometry(q, 1e-6);
  }
  SECTION("an area that ends exactly at the raster edge is accepted") {
    s.area = {100, 100, 10, 0, 30, 50, 3, 2};
    const ScanPlan q = plan(s);
    CHECK(q.out_width() == 30);
    CHECK(q.pixel_v(29, 49)[0] == Approx(4.85 * centre_fraction(100, 10, 3, 29)).margin(1e-5));
  }
}

TEST_CASE("rotation turns the scan about the field centre, beam shift moves it", "[unit][scan]") {
  ScanSettings s;
  s.area = {640, 480, 40, 20, 64, 48, 7, 9};
  for (double deg : {90.0, 30.0, -135.0, 180.0}) {
    s.rotation_deg = deg;
    s.shift = {0.125, -0.0625};
    INFO("rotation " << deg);
    check_geometry(plan(s), 1e-6);
  }
  SECTION("a quarter turn maps the scan x axis onto the field y axis, rigidly") {
    s.area = {512, 512, 0, 0, 0, 0, 1, 1};
    s.rotation_deg = 90, s.shift = {};
    const ScanPlan p = plan(s);
    // Raster x of pixel col becomes field y; raster y becomes field -x.
    const auto f = p.volts_to_field(p.pixel_v(511, 0)[0], p.pixel_v(511, 0)[1]);
    CHECK(f[0] == Approx(511.0 / 512).margin(1e-6));
    CHECK(f[1] == Approx(511.0 / 512).margin(1e-6));
    // Neighbouring pixels stay one raster position apart on a non-square raster too.
    s.area = {1000, 500, 0, 0, 0, 0, 1, 1};
    s.rotation_deg = 37;
    const ScanPlan q = plan(s, FieldVolts{0, 0, 5, 2.5});
    const auto a = q.pixel_v(10, 10), b = q.pixel_v(11, 10), c = q.pixel_v(10, 11);
    const double px = 1000.0 / 10.0;  // raster positions per volt: 5 V is 500 positions, x and y
    CHECK(std::hypot(b[0] - a[0], b[1] - a[1]) * px == Approx(1).margin(1e-4));
    CHECK(std::hypot(c[0] - a[0], c[1] - a[1]) * px == Approx(1).margin(1e-4));
  }
}

TEST_CASE("serpentine: every other line pass runs right to left", "[unit][scan]") {
  ScanSettings s;
  s.area = {64, 64, 0, 0, 16, 6, 4, 4};
  s.serpentine = true;
  s.settle_ns = 3 * s.dwell_ns;
  const ScanPlan p = plan(s);
  CHECK_FALSE(p.reversed(0, 0));
  CHECK(p.reversed(1, 0));
  CHECK_FALSE(p.reversed(2, 0));
  check_geometry(p, 1e-6);
  SECTION("a run-up settle continues each pass's ramp before its first pixel") {
    s.settle_run_up = true;
    const ScanPlan q = plan(s);
    CHECK(q.settle_samples() == 3);
    CHECK(q.first_col(0, 0) == -3);
    CHECK(q.first_col(1, 0) == 16 - 1 + 3);
    CHECK(q.park_v() == q.pixel_v(-3, 0));
    check_geometry(q, 1e-6);
    s.line_repeat = 2, s.frame_settle_ns = 10 * s.dwell_ns;
    check_geometry(plan(s), 1e-6);
  }
  SECTION("with line repeats the direction alternates through the passes") {
    s.line_repeat = 2;
    const ScanPlan q = plan(s);
    CHECK_FALSE(q.reversed(0, 0));
    CHECK(q.reversed(0, 1));
    CHECK_FALSE(q.reversed(1, 0));
    check_geometry(q, 1e-6);
    s.line_repeat = 3;
    const ScanPlan t = plan(s);
    CHECK(t.reversed(1, 0));
    CHECK_FALSE(t.reversed(1, 1));
    check_geometry(t, 1e-6);
  }
}

TEST_CASE("settle samples: ceil(settle / dwell - 0.01) repeats of each line's first point",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {32, 32, 0, 0, 0, 0, 1, 1};
  s.dwell_ns = 100;
  const auto settle_n = [&](double settle_ns) {
    s.settle_ns = settle_ns;
    return plan(s).settle_samples();
  };
  CHECK(settle_n(0) == 0);
  CHECK(settle_n(1000) == 10);  // exactly 10 dwells: no eleventh dose of the first pixel
  CHECK(settle_n(1000.5) == 10);
  CHECK(settle_n(1002) == 11);
  CHECK(settle_n(999) == 10);
  CHECK(settle_n(1) == 0);  // within 1 % of a dwell: no sample
  CHECK(settle_n(2) == 1);
  s.settle_ns = 250, s.frame_settle_ns = 20000;
  const ScanPlan p = plan(s);
  CHECK(p.settle_samples() == 3);
  CHECK(p.frame_settle_samples() == 200);
  CHECK(p.line_samples() == 35u);
  CHECK(p.frame_ao_samples() == 200u + 32u * 35u);
  check_geometry(p, 1e-6);
  SECTION("the settle counts use the dwell as the DAQ plays it (rounded)") {
    DaqTiming d = fast_daq();
    d.period_quantum_ns = 40;
    s.dwell_ns = 110;  // plays 120 ns
    s.settle_ns = 1200;
    const ScanPlan q = plan(s, {}, d);
    CHECK(q.ao_period_ns() == 120);
    CHECK(q.settle_samples() == 10);
  }
}

TEST_CASE("blocks hold whole lines, every pass, under the DAQ's cap", "[unit][scan]") {
  ScanSettings s;
  s.area = {256, 256, 0, 0, 100, 97, 1, 1};
  s.dwell_ns = 100;
  s.settle_ns = 500;         // 5 samples
  s.frame_settle_ns = 5000;  // 50 samples
  s.line_repeat = 2;
  s.frame_repeat = 3;
  const ScanPlan p = plan(s, {}, fast_daq(10000));
  CHECK(p.line_samples() == 105u);
  CHECK(p.lines_per_block() == (10000 - 50) / 210);
  CHECK(p.blocks() == (97 + 46) / 47);
  std::size_t sum = 0;
  int lines = 0;
  for (int b = 0; b < p.blocks(); ++b) {
    CHECK(p.block_first_line(b) == lines);
    CHECK(p.block_ao_samples(b) <= 10000u);
    CHECK(p.block_ao_samples(b) ==
          static_cast<std::size_t>(p.block_lines(b)) * 210u + (b == 0 ? 50u : 0u));
    sum += p.block_ao_samples(b);
    lines += p.block_lines(b);
  }
  CHECK(lines == 97);
  CHECK(sum == p.frame_ao_samples());
  CHECK(p.frame_ao_samples() == 50u + 97u * 210u);
  CHECK(p.total_ao_samples() == 3 * p.frame_ao_samples());
  CHECK(p.frame_time_ns() == Approx(3.0 * (50 + 97 * 210) * 100));
  CHECK(frame_waveform(p).size() == 2 * p.frame_ao_samples());
  check_geometry(p, 1e-6);
  SECTION("one block when the frame fits") {
    const ScanPlan q = plan(s);
    CHECK(q.blocks() == 1);
    CHECK(q.block_ao_samples(0) == q.frame_ao_samples());
  }
  SECTION("a line whose passes do not fit a block is refused, naming the cap") {
    CHECK_THAT(refusal(s, {}, fast_daq(250)), Contains("250 samples") && Contains("line_repeat"));
  }
  SECTION("a block or a waveform buffer out of range is a violated precondition") {
    std::vector<float> small(10);
    CHECK_THROWS_AS(p.waveform(0, small), std::invalid_argument);
    CHECK_THROWS_AS(p.block_ao_samples(p.blocks()), std::out_of_range);
    CHECK_THROWS_AS(p.block_lines(-1), std::out_of_range);
  }
}

TEST_CASE("the dwell is rounded to oversampling x the DAQ's quantum", "[unit][scan]") {
  ScanSettings s;
  s.area = {16, 16, 0, 0, 0, 0, 1, 1};
  DaqTiming d;
  d.min_ao_period_ns = 500, d.min_ai_period_ns = 200, d.period_quantum_ns = 50;
  s.dwell_ns = 1234;
  CHECK(plan(s, {}, d).ao_period_ns() == 1250);
  s.oversampling = 4;  // AI period a whole number of quanta: 1234 / 4 = 308.5 -> 300
  const ScanPlan p = plan(s, {}, d);
  CHECK(p.ao_period_ns() == 1200);
  CHECK(p.ai_period_ns() == 300);
  CHECK(p.ai_per_ao() == 4);
}

TEST_CASE("a dwell too short for the DAQ is refused with the shortest possible dwell named",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {16, 16, 0, 0, 0, 0, 1, 1};
  DaqTiming d;
  d.min_ao_period_ns = 500, d.min_ai_period_ns = 500, d.period_quantum_ns = 10;
  s.dwell_ns = 300;
  CHECK_THAT(refusal(s, {}, d),
             Contains("dwell 300 ns") && Contains("shortest possible dwell is 500 ns"));
  s.dwell_ns = 500;
  CHECK(plan(s, {}, d).ao_period_ns() == 500);
  s.oversampling = 4, s.dwell_ns = 1000;  // 4 AI samples of >= 500 ns
  CHECK_THAT(refusal(s, {}, d),
             Contains("shortest possible dwell is 2000 ns") && Contains("oversampling"));
  s.dwell_ns = 2000;
  CHECK(plan(s, {}, d).ao_period_ns() == 2000);
  d.min_ai_period_ns = 100;  // now the AO bounds it: 4 x 130 ns >= 500 ns
  s.dwell_ns = 400;
  CHECK_THAT(refusal(s, {}, d), Contains("shortest possible dwell is 520 ns"));
  s.dwell_ns = 520;
  CHECK(plan(s, {}, d).ao_period_ns() == 520);
}

TEST_CASE("every impossible scan value is refused, naming it", "[unit][scan]") {
  const ScanSettings good = [] {
    ScanSettings s;
    s.area = {1024, 1024, 0, 0, 0, 0, 1, 1};
    return s;
  }();
  REQUIRE(ScanPlan::make(good, {}, kWide, fast_daq()).ok());
  struct Case {
    const char* what;
    std::function<void(ScanSettings&)> edit;
    const char* named;
  };
  const std::vector<Case> cases = {
      {"width 0", [](ScanSettings& s) { s.area.width = 0; }, "raster width 0"},
      {"width too big", [](ScanSettings& s) { s.area.width = 16385; }, "raster width 16385"},
      {"height too big", [](ScanSettings& s) { s.area.height = 20000; }, "raster height 20000"},
      {"x offset", [](ScanSettings& s) { s.area.x_offset = 1024; }, "x_offset 1024"},
      {"negative y offset", [](ScanSettings& s) { s.area.y_offset = -1; }, "y_offset -1"},
      {"x step 0", [](ScanSettings& s) { s.area.x_step = 0; }, "x_step 0"},
      {"negative y step", [](ScanSettings& s) { s.area.y_step = -2; }, "y_step -2"},
      {"negative rep", [](ScanSettings& s) { s.area.x_rep = -1; }, "x_rep -1"},
      {"area past the edge",
       [](ScanSettings& s) { s.area.x_offset = 100, s.area.x_rep = 500, s.area.x_step = 2; },
       "1100 raster positions"},
      {"no pixel left", [](ScanSettings& s) { s.area.y_offset = 1000, s.area.y_step = 30; },
       "beyond the raster height"},
      {"dwell 0", [](ScanSettings& s) { s.dwell_ns = 0; }, "dwell 0 ns"},
      {"dwell NaN", [](ScanSettings& s) { s.dwell_ns = NAN; }, "dwell nan"},
      {"oversampling 0", [](ScanSettings& s) { s.oversampling = 0; }, "oversampling 0"},
      {"line repeat 0", [](ScanSettings& s) { s.line_repeat = 0; }, "line_repeat 0"},
      {"frame repeat -1", [](ScanSettings& s) { s.frame_repeat = -1; }, "frame_repeat -1"},
      {"bit depth 12", [](ScanSettings& s) { s.bit_depth = 12; }, "bit_depth 12"},
      {"negative settle", [](ScanSettings& s) { s.settle_ns = -5; }, "settle_ns -5"},
      {"infinite frame settle", [](ScanSettings& s) { s.frame_settle_ns = INFINITY; },
       "frame_settle_ns inf"},
      {"huge settle", [](ScanSettings& s) { s.settle_ns = 1e18; }, "settle_ns"},
      {"rotation NaN", [](ScanSettings& s) { s.rotation_deg = NAN; }, "rotation_deg"},
      {"shift inf", [](ScanSettings& s) { s.shift[1] = INFINITY; }, "shift y"},
      {"gain NaN", [](ScanSettings& s) { s.gain = NAN; }, "gain"},
  };
  for (const Case& c : cases) {
    ScanSettings s = good;
    c.edit(s);
    INFO(c.what);
    CHECK_THAT(refusal(s), Contains(c.named));
  }
  CHECK_THAT(refusal(good, FieldVolts{0, 0, 0, 4}), Contains("half volts"));
  CHECK_THAT(refusal(good, FieldVolts{NAN, 0, 4, 4}), Contains("centre_x_v"));
  CHECK_THAT(refusal(good, {}, fast_daq(), {SafeRange{1, -1}, SafeRange{}}),
             Contains("safe range of x"));
  DaqTiming d = fast_daq();
  d.period_quantum_ns = 0;
  CHECK_THAT(refusal(good, {}, d), Contains("quantum"));
  d = fast_daq(0);
  CHECK_THAT(refusal(good, {}, d), Contains("max_block_samples"));
}

TEST_CASE("a waveform that would leave the safe range is refused, naming axis, volts and fix",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {512, 512, 0, 0, 0, 0, 1, 1};
  const std::array<SafeRange, 2> safe{SafeRange{-5, 5}, SafeRange{-5, 5}};
  FieldVolts f{0, 0, 4.85, 4.85};
  REQUIRE(ScanPlan::make(s, f, safe, fast_daq()).ok());
  s.shift = {0.1, 0};  // the right edge moves to 4.85 (1 + 0.1 - 1/512) = 5.33 V
  const std::string why = refusal(s, f, fast_daq(), safe);
  CHECK_THAT(why, Contains("x deflection") && Contains("5.32") && Contains("[-5, 5]") &&
                      Contains("half_x_v") && Contains("beam shift"));
  s.shift = {0, 0}, s.rotation_deg = 45;  // the corners reach 4.85 sqrt(2) on y as well
  CHECK_THAT(refusal(s, f, fast_daq(), safe), Contains("deflection would reach"));
  s.rotation_deg = 0;
  f.centre_y_v = -0.5;
  CHECK_THAT(refusal(s, f, fast_daq(), safe), Contains("y deflection") && Contains("-5.3"));
  SECTION("a run-up settle's points count: 20 pixels before the line reach -5.219 V") {
    f.centre_y_v = 0;
    s.settle_ns = 20 * s.dwell_ns;
    REQUIRE(ScanPlan::make(s, f, safe, fast_daq()).ok());  // a hold stays on the first pixel
    s.settle_run_up = true;
    CHECK_THAT(refusal(s, f, fast_daq(), safe), Contains("x deflection would reach -5.219") &&
                                                    Contains("settle run-up (20 pixels)"));
  }
}
