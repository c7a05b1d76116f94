// Voltage safety and DAQ timing over random scan parameters (seeded): no waveform sample ever
// leaves the safe range when make() accepts, and make() refuses exactly when a sample would
// leave it; a too-short dwell names the shortest dwell, which the plan then accepts.
#include <catch2/catch.hpp>
#include <cmath>
#include <limits>
#include <random>
#include <regex>
#include <string>

#include "scan_rig.hpp"

using namespace semservo::scan;
using namespace semservo::scan::test;

namespace {

struct Draw {
  std::mt19937_64 rng;
  int log_int(int lo, int hi) {  // log-uniform integer in [lo, hi]
    const double v =
        std::exp(std::uniform_real_distribution<double>(std::log(lo), std::log(hi + 1.0))(rng));
    return std::clamp(static_cast<int>(v), lo, hi);
  }
  int integer(int lo, int hi) { return std::uniform_int_distribution<int>(lo, hi)(rng); }
  double real(double lo, double hi) { return std::uniform_real_distribution<double>(lo, hi)(rng); }
  bool coin(double p = 0.5) { return std::bernoulli_distribution(p)(rng); }
};

/// Random scan parameters on a raster up to 16384, with a small output (<= 40 x 40 pixels) so
/// every sample of every case can be checked.
ScanSettings random_settings(Draw& d) {
  ScanSettings s;
  ScanArea& a = s.area;
  a.width = d.log_int(1, 16384), a.height = d.log_int(1, 16384);
  a.x_step = d.log_int(1, a.width), a.y_step = d.log_int(1, a.height);
  const int max_x = a.width / a.x_step, max_y = a.height / a.y_step;
  a.x_rep = d.integer(1, std::min(40, max_x)), a.y_rep = d.integer(1, std::min(40, max_y));
  a.x_offset = d.integer(0, a.width - a.x_rep * a.x_step);
  a.y_offset = d.integer(0, a.height - a.y_rep * a.y_step);
  if (d.coin(0.2)) a.x_rep = 0;  // to the raster edge, when that stays small
  if (a.x_rep == 0 && (a.width - a.x_offset) / a.x_step > 40) a.x_rep = 1;
  s.dwell_ns = d.real(50, 5000);
  s.oversampling = d.integer(1, 4);
  s.line_repeat = d.integer(1, 3);
  s.settle_ns = d.coin() ? 0 : d.real(0, 4) * s.dwell_ns;
  s.frame_settle_ns = d.coin() ? 0 : d.real(0, 20) * s.dwell_ns;
  s.serpentine = d.coin();
  s.settle_run_up = d.coin();
  s.rotation_deg = d.coin(0.3) ? 0 : d.real(-180, 180);
  if (d.coin(0.6)) s.shift = {d.real(-0.6, 0.6), d.real(-0.6, 0.6)};
  return s;
}

FieldVolts random_field(Draw& d) {
  const double sx = d.coin(0.2) ? -1 : 1, sy = d.coin(0.2) ? -1 : 1;
  return {d.coin() ? 0 : d.real(-3, 3), d.coin() ? 0 : d.real(-3, 3), sx * d.real(0.5, 9),
          sy * d.real(0.5, 9)};
}

/// The lowest and highest value of every x and y sample of a whole frame, park point included.
std::array<SafeRange, 2> sample_extent(const ScanPlan& p, const std::vector<float>& w) {
  std::array<SafeRange, 2> e{SafeRange{1e300, -1e300}, SafeRange{1e300, -1e300}};
  const auto park = p.park_v();
  for (int a = 0; a < 2; ++a) e[a] = {park[a], park[a]};
  for (std::size_t i = 0; i < w.size(); ++i) {
    SafeRange& r = e[i % 2];
    r.min_v = std::min<double>(r.min_v, w[i]), r.max_v = std::max<double>(r.max_v, w[i]);
  }
  return e;
}

bool inside(const std::array<SafeRange, 2>& e, const std::array<SafeRange, 2>& safe) {
  return e[0].min_v >= safe[0].min_v && e[0].max_v <= safe[0].max_v &&
         e[1].min_v >= safe[1].min_v && e[1].max_v <= safe[1].max_v;
}

/// Safe ranges around the waveform: random, or tight on the waveform's own extreme (accepted)
/// or one float step inside it (refused), so the boundary itself is tested.
std::array<SafeRange, 2> random_safe(Draw& d, const std::array<SafeRange, 2>& e) {
  std::array<SafeRange, 2> safe{};
  for (int a = 0; a < 2; ++a) {
    safe[a] = {d.real(-12, -1), d.real(1, 12)};
    const int mode = d.integer(0, 5);
    const auto f = [](double v) { return static_cast<float>(v); };
    if (mode == 0) safe[a].min_v = e[a].min_v;
    if (mode == 1) safe[a].max_v = e[a].max_v;
    if (mode == 2) safe[a].min_v = std::nextafter(f(e[a].min_v), 1e30f);
    if (mode == 3) safe[a].max_v = std::nextafter(f(e[a].max_v), -1e30f);
    if (!(safe[a].min_v < safe[a].max_v)) safe[a] = {e[a].min_v - 1, e[a].max_v + 1};
  }
  return safe;
}

}  // namespace

TEST_CASE(
    "property: no waveform sample leaves the safe range, and make() refuses exactly "
    "when one would",
    "[unit][scan][property]") {
  Draw d{std::mt19937_64(20261224)};
  const int kCases = 2500;
  int accepted = 0, refused = 0, boundary = 0;
  for (int n = 0; n < kCases; ++n) {
    const ScanSettings s = random_settings(d);
    const FieldVolts f = random_field(d);
    auto wide = ScanPlan::make(s, f, kWide, fast_daq(d.log_int(200, 100000)));
    INFO("case " << n << ": " << (wide ? "" : wide.error().message()));
    REQUIRE(wide.ok());  // every drawn parameter is valid: only the safe range decides
    const std::vector<float> w = frame_waveform(*wide);
    const std::array<SafeRange, 2> e = sample_extent(*wide, w);
    // The bound make() checks is the waveform's true extent, bit for bit.
    const std::array<SafeRange, 2> bound = wide->extent_v();
    REQUIRE(bound[0].min_v == e[0].min_v);
    REQUIRE(bound[0].max_v == e[0].max_v);
    REQUIRE(bound[1].min_v == e[1].min_v);
    REQUIRE(bound[1].max_v == e[1].max_v);
    // ... and the extremes of the field corners of the geometry (independent formula), to
    // float precision.
    // Every pass's two ends: columns 0..n-1, extended by a run-up settle before the start
    // (left of a forward pass, right of a reversed one).
    std::array<SafeRange, 2> corners{SafeRange{1e300, -1e300}, SafeRange{1e300, -1e300}};
    const int ru = s.settle_run_up ? wide->settle_samples() : 0, w_px = wide->out_width();
    for (int l = 0; l < wide->out_height(); ++l)
      for (int r = 0; r < s.line_repeat; ++r) {
        const bool rev = s.serpentine && (l * s.line_repeat + r) % 2 == 1;
        for (int c : {rev ? 0 : -ru, rev ? w_px - 1 + ru : w_px - 1}) {
          const auto u = expected_field(s, c, l);
          const double v[2] = {f.centre_x_v + u[0] * f.half_x_v, f.centre_y_v + u[1] * f.half_y_v};
          for (int a = 0; a < 2; ++a)
            corners[a] = {std::min(corners[a].min_v, v[a]), std::max(corners[a].max_v, v[a])};
        }
      }
    for (int a = 0; a < 2; ++a) {
      REQUIRE(corners[a].min_v == Approx(e[a].min_v).margin(1e-5));
      REQUIRE(corners[a].max_v == Approx(e[a].max_v).margin(1e-5));
    }

    const std::array<SafeRange, 2> safe = random_safe(d, e);
    boundary += (safe[0].min_v == e[0].min_v || safe[0].max_v == e[0].max_v ||
                 safe[1].min_v == e[1].min_v || safe[1].max_v == e[1].max_v);
    auto p = ScanPlan::make(s, f, safe, fast_daq(d.log_int(200, 100000)));
    REQUIRE(p.ok() == inside(e, safe));
    if (!p.ok()) {
      ++refused;
      REQUIRE(p.error().message().find("safe range") != std::string::npos);
      continue;
    }
    ++accepted;
    const std::vector<float> v = frame_waveform(*p);
    REQUIRE(v == w);  // blocks split differently, the same samples
    for (std::size_t i = 0; i < v.size(); ++i) {
      const SafeRange& r = safe[i % 2];
      REQUIRE(v[i] >= r.min_v);
      REQUIRE(v[i] <= r.max_v);
    }
    const auto park = p->park_v();
    REQUIRE(inside({SafeRange{park[0], park[0]}, SafeRange{park[1], park[1]}}, safe));
  }
  INFO("accepted " << accepted << ", refused " << refused << ", on the boundary " << boundary);
  CHECK(accepted > kCases / 5);
  CHECK(refused > kCases / 5);
  CHECK(boundary > kCases / 10);
}

TEST_CASE("property: a too-short dwell names the shortest dwell, and that dwell plays",
          "[unit][scan][property]") {
  Draw d{std::mt19937_64(7)};
  const std::regex named("shortest possible dwell is ([0-9.e+]+) ns");
  int refusals = 0;
  for (int n = 0; n < 2000; ++n) {
    ScanSettings s;
    s.area = {64, 64, 0, 0, 4, 4, 1, 1};
    s.oversampling = d.integer(1, 8);
    DaqTiming t;
    t.period_quantum_ns = std::array<double, 4>{1, 10, 25, 50}[d.integer(0, 3)];
    t.min_ao_period_ns = d.real(100, 2000);
    t.min_ai_period_ns = d.coin(0.2) ? 0 : d.real(50, 2000);
    s.dwell_ns = d.real(10, 8000);
    INFO("case " << n << ": osr " << s.oversampling << " dwell " << s.dwell_ns << " quantum "
                 << t.period_quantum_ns << " ao " << t.min_ao_period_ns << " ai "
                 << t.min_ai_period_ns);
    auto p = ScanPlan::make(s, {}, kWide, t);
    if (p.ok()) {  // what plays respects both limits, on the quantum
      const double ai = p->ai_period_ns();
      REQUIRE(p->ao_period_ns() >= t.min_ao_period_ns - 1e-9);
      REQUIRE(ai >= t.min_ai_period_ns - 1e-9);
      REQUIRE(std::abs(ai / t.period_quantum_ns - std::round(ai / t.period_quantum_ns)) < 1e-9);
      const double step = s.oversampling * t.period_quantum_ns;  // rounded to the nearest step
      REQUIRE((std::abs(p->ao_period_ns() - s.dwell_ns) <= 0.5 * step + 1e-9 ||
               p->ao_period_ns() == step));
      continue;
    }
    ++refusals;
    std::smatch m;
    const std::string why = p.error().message();
    INFO(why);
    REQUIRE(std::regex_search(why, m, named));
    const double shortest = std::stod(m[1].str());
    s.dwell_ns = shortest;
    auto ok = ScanPlan::make(s, {}, kWide, t);
    REQUIRE(ok.ok());
    REQUIRE(ok->ao_period_ns() == Approx(shortest));
    const double step = s.oversampling * t.period_quantum_ns;
    if (shortest - step > 0) {
      s.dwell_ns = shortest - step;  // one step shorter plays too fast
      REQUIRE_FALSE(ScanPlan::make(s, {}, kWide, t).ok());
    }
  }
  CHECK(refusals > 200);
}
