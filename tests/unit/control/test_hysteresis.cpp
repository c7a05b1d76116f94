// Hysteresis models: thesis polynomials, the PI model and its inverse, identification and
// feed-forward compensation against a plant whose loop is 10-15 % of the range.
#include <catch2/catch.hpp>

#include <cmath>
#include <random>

#include "semservo/control/hysteresis.hpp"

using namespace semservo::control;

namespace {

/// A "true" piezo that is not in the identified model class: 40 play operators with uneven
/// weights followed by a quadratic output map, over -20..130 V and about 100 um.
class TruePiezo {
 public:
  explicit TruePiezo(double loop_strength, double bend = 0.15) : bend_(bend) {
    const int n = 40;
    std::vector<double> r, p;
    for (int i = 0; i < n; ++i) {
      r.push_back(75.0 * i / n);
      p.push_back(i == 0 ? 1.0
                         : loop_strength * std::exp(-3.0 * i / n) * (1.0 + 0.3 * std::sin(i)));
    }
    pi_ = PrandtlIshlinskii(r, p);
    // Normalise so a full -20..130 V sweep spans about 100 um.
    double top = 0;
    {
      PrandtlIshlinskii probe = pi_;
      top = probe.apply(150.0);
    }
    gain_ = 100.0 / (top + bend_ * top * top / 150.0);
    pi_.reset_from_above(0.0);  // the stage was last driven down to -20 V
  }
  double apply(double u_v) {
    const double z = pi_.apply(u_v + 20.0);
    return gain_ * (z + bend_ * z * z / 150.0);
  }

 private:
  PrandtlIshlinskii pi_;
  double bend_, gain_ = 1;
};

std::vector<double> run(TruePiezo plant, const std::vector<double>& u) {
  std::vector<double> y;
  for (double v : u) y.push_back(plant.apply(v));
  return y;
}

}  // namespace

TEST_CASE("thesis polynomials: tables 5.1/5.2 and a least-squares refit", "[unit][hysteresis]") {
  const auto x = thesis_polynomials_x();
  CHECK(x.ascending.voltage_v(0.0) == Approx(-19.018));
  CHECK(x.descending.voltage_v(0.0) == Approx(-21.086));
  // Near mid-travel the ascending branch needs more voltage than the descending one.
  CHECK(x.ascending.voltage_v(40.0) > x.descending.voltage_v(40.0));
  std::vector<double> d, v;
  for (int i = 0; i <= 80; ++i) {
    d.push_back(i);
    v.push_back(x.ascending.voltage_v(i));
  }
  const auto fit = fit_branch_polynomial(d, v);
  for (double di : {0.0, 17.0, 55.5, 80.0})
    CHECK(fit.voltage_v(di) == Approx(x.ascending.voltage_v(di)).margin(1e-6));
  CHECK_THROWS_AS(fit_branch_polynomial(std::vector<double>{1, 2}, std::vector<double>{1, 2}),
                  std::invalid_argument);
  const auto sweep = sweep_voltages();
  CHECK(sweep.size() == 130 + 129);
  CHECK(sweep.front() == -19.0);
  CHECK(*std::max_element(sweep.begin(), sweep.end()) == 110.0);
  CHECK(sweep.back() == -19.0);
}

TEST_CASE("PI model: the analytic inverse undoes the model", "[unit][hysteresis]") {
  std::vector<double> r{0, 5, 12, 20, 33, 47}, p{0.6, 0.2, 0.15, 0.1, 0.05, 0.02};
  PrandtlIshlinskii model(r, p);
  PrandtlIshlinskii inv = model.inverse();
  model.reset(0);
  inv.reset(0);
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> step(-15, 15);
  double u = 0, worst = 0;
  for (int k = 0; k < 2000; ++k) {
    u = std::clamp(u + step(rng), 0.0, 150.0);
    const double y = model.apply(u);
    worst = std::max(worst, std::abs(inv.apply(y) - u));
  }
  CHECK(worst < 1e-9);
  CHECK_THROWS_AS(PrandtlIshlinskii({0, 3, 2}, {1, 1, 1}), std::invalid_argument);
}

TEST_CASE("NNLS keeps constrained weights non-negative and fits free terms", "[unit][hysteresis]") {
  // y = 2 a - 0 b + 3 (free) with b's true weight negative (-1): NNLS must clip it to 0.
  std::vector<std::vector<double>> rows;
  std::vector<double> y;
  for (int i = 0; i < 30; ++i) {
    const double a = i, b = std::sin(i);
    rows.push_back({a, b, 1.0});
    y.push_back(2 * a - 1 * b + 3);
  }
  auto x = nnls(rows, y, {true, true, false});
  CHECK(x[1] == Approx(0.0).margin(1e-12));
  CHECK(x[0] == Approx(2.0).margin(0.05));
}

TEST_CASE("PI identification from the thesis sweep and feed-forward compensation",
          "[unit][hysteresis]") {
  for (double strength : {0.07, 0.11}) {
    TruePiezo plant(strength);
    const auto u = sweep_voltages();  // -19 -> 110 -> -19 V in 1 V steps
    const auto y = run(plant, u);
    const double loop = loop_width_fraction(u, y);
    INFO("loop width " << loop * 100 << " %");
    REQUIRE(loop > 0.09);
    REQUIRE(loop < 0.16);

    const HysteresisModel model = identify_prandtl_ishlinskii(u, y);
    const auto y_model = simulate(model, u);
    CHECK(max_error_fraction(y_model, y, y) < 0.01);

    // Track a desired trajectory with major and minor loops inside the identified range.
    const auto [y_min, y_max] = std::minmax_element(y.begin(), y.end());
    const double d_lo = *y_min + 1.0, d_hi = *y_max - 1.0;
    std::vector<double> desired;
    auto ramp = [&](double a, double b, int n) {
      for (int i = 1; i <= n; ++i) desired.push_back(a + (b - a) * i / n);
    };
    desired.push_back(d_lo);
    ramp(d_lo, d_hi, 120);
    ramp(d_hi, d_lo + 0.3 * (d_hi - d_lo), 60);
    ramp(d_lo + 0.3 * (d_hi - d_lo), d_lo + 0.7 * (d_hi - d_lo), 40);
    ramp(d_lo + 0.7 * (d_hi - d_lo), d_lo, 80);

    TruePiezo fresh(strength);
    PiCompensator comp(model);
    comp.reset(-19.0);
    std::vector<double> achieved;
    (void)fresh.apply(-19.0);
    for (double d : desired) achieved.push_back(fresh.apply(comp.voltage_for_um(d)));
    const double residual = max_error_fraction(achieved, desired, y);

    // Uncompensated: a straight line through the sweep end points.
    TruePiezo naive_plant(strength);
    (void)naive_plant.apply(-19.0);
    const double gain = (y[129] - y[0]) / (110.0 + 19.0);
    std::vector<double> naive;
    for (double d : desired) naive.push_back(naive_plant.apply(-19.0 + (d - y[0]) / gain));
    const double uncompensated = max_error_fraction(naive, desired, y);
    INFO("residual " << residual * 100 << " %, uncompensated " << uncompensated * 100 << " %");
    CHECK(residual <= 0.01);
    CHECK(uncompensated > 0.04);
  }
}

TEST_CASE("thesis-style polynomial compensation on the same plant", "[unit][hysteresis]") {
  TruePiezo plant(0.12);
  const auto u = sweep_voltages();
  const auto y = run(plant, u);
  const auto poly = fit_sweep_polynomials(u, y);
  // On the major loop itself the branch polynomials reproduce the sweep well.
  PolynomialCompensator comp(poly, -20, 130);
  TruePiezo fresh(0.12);
  (void)fresh.apply(-19.0);
  std::vector<double> desired(y.begin(), y.end()), achieved;
  for (double d : desired) achieved.push_back(fresh.apply(comp.voltage_for_um(d)));
  CHECK(max_error_fraction(achieved, desired, y) < 0.03);
}
