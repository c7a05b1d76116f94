// PI identification and feed-forward on the simulator's piezo axis (hysteresis, logarithmic
// creep, settling), scored against its true displacement: the residual after compensation stays
// within 1 % of the range once the zero point that creep moves is measured again.
#include <catch2/catch.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>

#include "semservo/control/hysteresis.hpp"
#include "semservo/sim/piezo_stage.hpp"

using namespace semservo;

namespace {

constexpr std::int64_t kFrameNs = 400'000'000;  // one 512x512 frame at 300x: the servo pace
constexpr std::int64_t kSettleNs = 10'000'000;

/// The simulated x axis of the stage, driven one set point per frame; measurements are the true
/// displacement at mid-frame plus registration noise (image measurements stand in for it).
struct Plant {
  sim::PiezoStage stage;
  std::int64_t t_ns = 0;
  std::mt19937 rng{7};
  std::normal_distribution<double> noise{0.0, 0.02};
  void command(double v) {
    stage.command(0, v, t_ns);
    t_ns += kSettleNs;
  }
  double measure() {
    const double y = stage.displacement_um(0, t_ns + kFrameNs / 2);
    t_ns += kFrameNs;
    return y + noise(rng);
  }
  double truth() const { return stage.displacement_um(0, t_ns); }
  void wait_s(double s) { t_ns += static_cast<std::int64_t>(s * 1e9); }
};

}  // namespace

TEST_CASE("PI feed-forward on the simulated piezo: residual within 1 % of range against truth",
          "[unit][hysteresis][sim]") {
  Plant plant;
  plant.command(-19);
  plant.wait_s(5);
  const double y0_meas = plant.measure();
  const double y0_true = plant.truth();
  std::vector<double> u, y, y_true;
  for (double v : control::sweep_voltages()) {
    plant.command(v);
    y.push_back(plant.measure() - y0_meas);
    y_true.push_back(plant.truth() - y0_true);
    u.push_back(v);
  }
  control::PiIdentificationOptions io;
  io.operators = 32;
  const control::HysteresisModel model = control::identify_prandtl_ishlinskii(u, y, io);
  const double loop = control::loop_width_fraction(u, y_true);
  const auto [ymin, ymax] = std::minmax_element(y_true.begin(), y_true.end());
  const double range = *ymax - *ymin;

  const double lo = *ymin + 1.5, hi = *ymax - 1.5;
  std::vector<double> desired{lo};
  auto ramp = [&](double a, double b, int n) {
    for (int i = 1; i <= n; ++i) desired.push_back(a + (b - a) * i / n);
  };
  ramp(lo, hi, 80);
  ramp(hi, lo + 0.3 * (hi - lo), 40);
  ramp(lo + 0.3 * (hi - lo), lo + 0.75 * (hi - lo), 26);
  ramp(lo + 0.75 * (hi - lo), lo, 40);

  // What the experiment does between identification and tracking: other trajectories (here an
  // uncompensated one) and a minute at rest. Their creep moves the zero point.
  const double gain = (y[129] - y[0]) / (110.0 + 19.0);
  auto earlier_work = [&](Plant& p) {
    p.command(-19);
    p.wait_s(60);
    for (double d : desired) {
      p.command(-19.0 + d / gain);
      (void)p.measure();
    }
    p.command(-19);
    p.wait_s(60);
  };
  auto track = [&](Plant p, bool remeasure_zero) {
    earlier_work(p);
    control::PiCompensator comp(model);
    comp.reset(-19);
    if (remeasure_zero) {
      const double m = p.measure() - y0_meas;
      comp.rezero(m);
      CHECK(comp.predicted_um() ==
            Approx(m).margin(1e-9));  // the model now reads the measured zero
    }
    double e = 0, mean = 0;
    std::vector<double> err;
    for (double d : desired) {
      p.command(comp.voltage_for_um(d));
      (void)p.measure();
      err.push_back(p.truth() - y0_true - d);  // in the identification's frame, as the model
      mean += err.back() / double(desired.size());
    }
    double about = 0;
    for (double v : err) {
      e = std::max(e, std::abs(v));
      about = std::max(about, std::abs(v - mean));
    }
    std::printf(
        "  zero re-measured %d: max error %.3f %% of range, %.3f %% about the mean, mean %+.3f "
        "um\n",
        remeasure_zero, 100 * e / range, 100 * about / range, mean);
    return e / range;
  };
  const double plain = track(plant, false);
  const double rezero = track(plant, true);
  std::printf(
      "sim piezo x: loop %.2f %% of %.1f um, PI identification residual vs truth %.3f %%, tracking "
      "%zu set points: max error "
      "%.3f %% (zero as identified), %.3f %% (zero re-measured)\n",
      100 * loop, range,
      100 * control::max_error_fraction(control::simulate(model, u), y_true, y_true),
      desired.size(), 100 * plain, 100 * rezero);
  CHECK(loop > 0.09);  // a 10-15 % loop to compensate
  CHECK(control::max_error_fraction(control::simulate(model, u), y_true, y_true) <= 0.01);
  CHECK(rezero <= 0.01);
  CHECK(rezero < plain);
}
