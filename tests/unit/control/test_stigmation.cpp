// The stigmation line searches on synthetic sharpness surfaces with known optima.
#include <catch2/catch.hpp>
#include <cmath>
#include <random>

#include "semservo/control/stigmation.hpp"

using namespace semservo::control;

namespace {
/// A probe blurred by the residual astigmatism: S = 1 / sqrt(s0^2 + c |k (s - s*)|^2) over the
/// stigmators (and a defocus term), with relative noise.
struct Surface {
  double bx = 17, by = -23, bf = 862.4;
  double noise = 0;
  std::mt19937 rng{3};
  double operator()(double x, double y, double f) {
    if (std::isnan(f)) f = bf;  // no focus line: at the best focus
    const double r2 = (x - bx) * (x - bx) + (y - by) * (y - by);
    const double s = 1 / std::sqrt(1 + 0.02 * r2 + 4 * (f - bf) * (f - bf));
    return s * (1 + noise * std::normal_distribution<double>()(rng));
  }
};

StigmationResult run(StigmationSearch& search, Surface& S, int& frames) {
  frames = 0;
  while (auto p = search.next()) {
    search.observe(S(p->stigmator_x, p->stigmator_y, p->focus));
    ++frames;
  }
  return search.result();
}

StigmationOptions stig_only() {
  StigmationOptions o;
  o.schedule = {{StigAxis::stigmator_x, 50, 5},
                {StigAxis::stigmator_y, 50, 5},
                {StigAxis::stigmator_x, 12.5, 5},
                {StigAxis::stigmator_y, 12.5, 5}};
  return o;
}
}  // namespace

TEST_CASE("fit_line_peak: vertex of a symmetric peak, bracketing, contrast", "[unit][control]") {
  std::vector<LineSample> s;
  for (double x = -4; x <= 4; x += 1) s.push_back({x, 10 - (x - 0.3) * (x - 0.3)});
  LinePeak p = fit_line_peak(s);
  CHECK(p.bracketed);
  CHECK(p.x == Approx(0.3).margin(1e-9));
  CHECK(p.contrast == Approx((9.91 - (10 - 4.3 * 4.3)) / 9.91));
  // Monotonic: not bracketed, the best sample.
  std::vector<LineSample> m{{0, 1}, {1, 2}, {2, 3}};
  p = fit_line_peak(m);
  CHECK_FALSE(p.bracketed);
  CHECK(p.x == 2);
}

TEST_CASE("line search extends past an end where the best sample sits, not past the range",
          "[unit][control]") {
  LineSearch ls(0, 10, 5, -100, 100);
  int n = 0;
  while (auto x = ls.next()) {
    ls.observe(*x, -std::abs(*x - 17));  // peak at 17, beyond the line's +10
    ++n;
  }
  CHECK(n == 7);  // 5 + 2 extensions (15, 20)
  CHECK(ls.peak().bracketed);
  CHECK(ls.peak().x == Approx(17).margin(2.5));
  LineSearch edge(95, 10, 5, -100, 100);  // shifted inside: 80..100
  while (auto x = edge.next()) edge.observe(*x, *x);
  CHECK(edge.samples().size() == 5);
  CHECK(edge.samples().front().x >= 80 - 1e-9);
  CHECK_FALSE(edge.peak().bracketed);
}

TEST_CASE("stigmation search finds both stigmators from 35 % off within its budget",
          "[unit][control]") {
  Surface S;
  S.noise = 0.005;
  for (auto [x0, y0] : {std::pair{17 + 35.0, -23 - 30.0}, {17 - 40.0, -23 + 32.0}}) {
    StigmationSearch search(stig_only(), x0, y0, NAN);
    int frames = 0;
    const StigmationResult r = run(search, S, frames);
    INFO(r.reason);
    REQUIRE(r.ok);
    CHECK(std::abs(r.stigmator_x - S.bx) < 1.5);
    CHECK(std::abs(r.stigmator_y - S.by) < 1.5);
    CHECK(r.bracketed);
    CHECK(r.confidence > 0.5);
    CHECK(frames <= 28);
  }
}

TEST_CASE("stigmation search with focus lines and the frame budget", "[unit][control]") {
  Surface S;
  StigmationOptions o = stig_only();
  o.schedule.insert(o.schedule.begin(), {StigAxis::focus, 1, 4});
  o.schedule.insert(o.schedule.begin() + 3, {StigAxis::focus, 1, 4});
  o.max_frames = 28;  // the planned 28: no room for extensions
  StigmationSearch search(o, 60, 10, 863);
  int frames = 0;
  const StigmationResult r = run(search, S, frames);
  REQUIRE(r.ok);
  CHECK(frames <= 28);
  CHECK(std::abs(r.focus - S.bf) < 0.3);
  CHECK(std::abs(r.stigmator_x - S.bx) < 1.5);
  CHECK(std::abs(r.stigmator_y - S.by) < 1.5);
  CHECK_THROWS_AS(StigmationSearch(o, 0, 0, NAN), std::invalid_argument);
  StigmationSearch bad(stig_only(), 0, 0, NAN);
  REQUIRE(bad.next());
  CHECK_THROWS_AS(bad.observe(NAN), std::invalid_argument);
}

TEST_CASE("stigmation search refuses a flat field and an unbracketed optimum", "[unit][control]") {
  StigmationSearch flat(stig_only(), 0, 0, NAN);
  while (auto p = flat.next()) flat.observe(1.0);
  StigmationResult r = flat.result();
  CHECK_FALSE(r.ok);
  CHECK_THAT(r.reason, Catch::Contains("does not change"));
  // The optimum beyond the range: the line ends at the limit and cannot bracket it.
  StigmationSearch far(stig_only(), 80, 0, NAN);
  while (auto p = far.next())
    far.observe(1 / (1 + std::abs(p->stigmator_x - 130)) + 1e-3 * -p->stigmator_y * p->stigmator_y);
  r = far.result();
  CHECK_FALSE(r.ok);
  CHECK_THAT(r.reason, Catch::Contains("stigmator_x") && Catch::Contains("bracket"));
}
