// Servo laws on synthetic image shifts: the image is rendered analytically at the true stage
// offset, so the error against ground truth is exact.
#include <catch2/catch.hpp>

#include <cmath>
#include <random>

#include <opencv2/core.hpp>

#include "semservo/control/servo.hpp"
#include "semservo/vision/registration.hpp"

using namespace semservo;
using namespace semservo::control;

namespace {

/// Smooth random specimen: Gaussian blobs plus soft-edged bars, evaluated at any sub-pixel shift.
class Specimen {
 public:
  /// `fine` adds many small grains (gold-on-carbon like texture) to the smooth parts.
  explicit Specimen(unsigned seed, int size = 256, bool fine = false) : size_(size) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<double> pos(-0.2 * size, 1.2 * size), amp(-1, 1), sig(3.0, 14.0),
        len(10, 60), grain(1.2, 3.0);
    for (int i = 0; i < 90; ++i) blobs_.push_back({pos(rng), pos(rng), amp(rng), sig(rng)});
    if (fine)
      for (int i = 0; i < 1500; ++i) blobs_.push_back({pos(rng), pos(rng), amp(rng), grain(rng)});
    for (int i = 0; i < 6; ++i)
      bars_.push_back({pos(rng), pos(rng), len(rng), len(rng) * 0.3, amp(rng)});
  }
  /// Content shifted by (sx, sy): image(x, y) = f(x - sx, y - sy); brightness b, contrast c.
  cv::Mat render(double sx, double sy, double noise_sigma = 0, double contrast = 1,
                 double brightness = 0, unsigned noise_seed = 1) const {
    cv::Mat img(size_, size_, CV_32F);
    std::mt19937 rng(noise_seed);
    std::normal_distribution<double> noise(0, noise_sigma > 0 ? noise_sigma : 1);
    for (int y = 0; y < size_; ++y) {
      auto* row = img.ptr<float>(y);
      for (int x = 0; x < size_; ++x) {
        const double u = x - sx, v = y - sy;
        double f = 100;
        for (const auto& b : blobs_) {
          const double dx = u - b.x, dy = v - b.y;
          const double r2 = dx * dx + dy * dy;
          if (r2 < 16 * b.s * b.s) f += 40 * b.a * std::exp(-r2 / (2 * b.s * b.s));
        }
        for (const auto& r : bars_) {
          const double ex = 0.5 * (std::tanh((u - r.x) / 1.5) - std::tanh((u - r.x - r.w) / 1.5));
          const double ey = 0.5 * (std::tanh((v - r.y) / 1.5) - std::tanh((v - r.y - r.h) / 1.5));
          f += 50 * r.a * ex * ey;
        }
        f = brightness + contrast * f;
        if (noise_sigma > 0) f += noise(rng);
        row[x] = static_cast<float>(f);
      }
    }
    return img;
  }

 private:
  struct Blob {
    double x, y, a, s;
  };
  struct Bar {
    double x, y, w, h, a;
  };
  int size_;
  std::vector<Blob> blobs_;
  std::vector<Bar> bars_;
};

struct Outcome {
  double final_error_px = 1e9;
  int iterations = 0;
  ServoState state = ServoState::running;
};

}  // namespace

TEST_CASE("stage-to-image calibration from small moves", "[unit][servo]") {
  const auto truth = StageImageCalibration::from_pixel_size(707.7, 4.0);  // 300x, rotated 4 deg
  StageCalibrationPlan plan(2.0);
  while (auto target = plan.next_target_um())
    plan.tell_shift_px(truth.image_px(*target) + Eigen::Vector2d(0.01, -0.02));
  const auto fit = plan.result();
  CHECK(fit.rotation_deg() == Approx(4.0).margin(0.3));
  CHECK(fit.scale_px_per_um(0) == Approx(1000.0 / 707.7).epsilon(0.01));
  CHECK(fit.scale_px_per_um(1) == Approx(1000.0 / 707.7).epsilon(0.01));
  const std::vector<Eigen::Vector2d> same{{1, 0}, {2, 0}};
  CHECK_THROWS_AS(calibrate_stage_to_image(same, same), std::invalid_argument);
}

TEST_CASE(
    "photometric VS converges on synthetic shifts, noisy and with brightness/contrast "
    "changes",
    "[unit][servo]") {
  const Specimen specimen(42);
  const auto calib = StageImageCalibration::from_pixel_size(707.7, 2.0);  // 300x
  struct Case {
    const char* name;
    double noise;
    bool vary_bc;
    Eigen::Vector2d start_px;
  };
  const Case cases[] = {{"clean", 0.0, false, {14.0, -10.0}},
                        {"noisy (fast scan)", 8.0, false, {-12.0, 9.0}},
                        {"brightness/contrast +-30 %", 3.0, true, {10.0, 12.0}}};
  for (const auto& c : cases) {
    DYNAMIC_SECTION(c.name) {
      const cv::Mat desired = specimen.render(0, 0, c.noise, 1, 0, 99);
      PhotometricServo law(desired, calib);
      ConvergenceOptions copt;
      copt.threshold_px = 0.15;
      ConvergenceMonitor monitor(copt);
      // Stage offset from the desired position, in um; the content shift is J * offset.
      Eigen::Vector2d offset_um = calib.stage_um(c.start_px);
      double err = 1e9;
      for (int k = 0; k < 20 && monitor.state() == ServoState::running; ++k) {
        const Eigen::Vector2d s = calib.image_px(offset_um);
        const double contrast = c.vary_bc ? 1.0 + 0.3 * std::sin(1.3 * k) : 1.0;
        const double bright = c.vary_bc ? 30.0 * std::cos(0.9 * k) : 0.0;
        const auto step =
            law.step(specimen.render(s.x(), s.y(), c.noise, contrast, bright, 100 + k));
        offset_um += step.d_um;
        err = calib.image_px(offset_um).norm();
        monitor.tell(step.error_px);
      }
      INFO(c.name << ": final error " << err << " px after " << monitor.iterations()
                  << " iterations, " << to_string(monitor.state()) << " " << monitor.reason());
      CHECK(err < 0.3);
      CHECK(monitor.iterations() <= 20);
    }
  }
}

TEST_CASE("Fourier VS with phase correlation converges within 0.1 px", "[unit][servo]") {
  const Specimen specimen(7, 256, true);
  const auto calib = StageImageCalibration::from_pixel_size(265.4, -3.0);  // 800x
  // The law uses a calibration 5 % and 2 deg off, as a real cVp would be.
  const auto law_calib = StageImageCalibration::from_pixel_size(265.4 * 1.05, -1.0);
  FourierServo law(law_calib);
  vision::PhaseCorrelator pc;
  const double noise = 6.0;
  pc.set_reference(specimen.render(0, 0, noise, 1, 0, 5));
  ConvergenceMonitor monitor{ConvergenceOptions{}};
  Eigen::Vector2d offset_um = calib.stage_um({-30.0, 22.0});
  double err = 1e9;
  for (int k = 0; k < 20 && monitor.state() == ServoState::running; ++k) {
    const Eigen::Vector2d s = calib.image_px(offset_um);
    const double contrast = 1.0 + 0.3 * std::sin(0.7 * k), bright = 25.0 * std::sin(1.1 * k);
    const auto reg = pc.estimate(specimen.render(s.x(), s.y(), noise, contrast, bright, 200 + k));
    REQUIRE(reg.ok);
    const auto step = law.step({reg.dx_px, reg.dy_px, 0.0}, 0.45);
    CHECK(step.lambda >= 0.5 - 1e-12);
    CHECK(step.lambda <= 0.9 + 1e-12);
    monitor.tell(step.error_px);
    offset_um += step.d_um;
    err = calib.image_px(offset_um).norm();
  }
  INFO("final error " << err << " px, " << monitor.iterations() << " iterations, "
                      << monitor.reason());
  CHECK(monitor.state() == ServoState::converged);
  CHECK(err < 0.1);
  // Rotation (log-polar measurement) decays with lambda_omega for stages that can rotate.
  double theta = 4.0;
  for (int k = 0; k < 10; ++k) theta += law.step({0, 0, theta}).d_theta_deg;
  CHECK(std::abs(theta) < 0.01);
  // Pure translation along stage x: the command undoes the image motion through cVp.
  const auto s =
      FourierServo(calib).step({calib.image_px({2.0, 0.0}).x(), calib.image_px({2.0, 0.0}).y(), 0});
  CHECK(s.d_um.x() == Approx(-2.0 * s.lambda).margin(1e-9));
  CHECK(s.d_um.y() == Approx(0.0).margin(1e-9));
}

TEST_CASE("velocity -> displacement -> voltage through the hysteresis inverse", "[unit][servo]") {
  DisplacementIntegrator trapezoid({1.0, 2.0}, true);
  trapezoid.tell_velocity({2.0, 0.0}, 0.5);  // v_avg = 1 -> +0.5 um
  CHECK(trapezoid.displacement_um().x() == Approx(1.5));
  trapezoid.tell_velocity({2.0, 0.0}, 0.5);  // v_avg = 2 -> +1 um
  CHECK(trapezoid.displacement_um().x() == Approx(2.5));
  trapezoid.clamp({0, 0}, {2, 1});
  CHECK(trapezoid.displacement_um() == Eigen::Vector2d(2, 1));

  // A linear PI model (no hysteresis): voltages follow the gain exactly.
  HysteresisModel m;
  m.u0_v = -20;
  m.pi = PrandtlIshlinskii({0.0}, {100.0 / 150.0});
  m.start_from_above = false;
  StageVoltageMap map{PiCompensator(m), PiCompensator(m)};
  map.reset({-20, -20});
  const Eigen::Vector2d v = map.voltages_for_um({10.0, 50.0});
  CHECK(v.x() == Approx(-5.0).margin(1e-6));
  CHECK(v.y() == Approx(55.0).margin(1e-6));
  auto [lo, hi] = map.reachable_um();
  CHECK(hi.x() == Approx(100.0).margin(1e-6));
  CHECK(lo.x() == Approx(0.0).margin(1e-6));
}

TEST_CASE("convergence monitor: converged, diverged, lost frames, iteration budget",
          "[unit][servo]") {
  ConvergenceOptions o;
  o.threshold_px = 0.1;
  o.frames_below = 2;
  o.max_iterations = 5;
  {
    ConvergenceMonitor m(o);
    for (double e : {5.0, 1.0, 0.05}) CHECK(m.tell(e) == ServoState::running);
    CHECK(m.tell(0.04) == ServoState::converged);
  }
  {
    ConvergenceMonitor m(o);
    m.tell(2.0);
    m.tell(7.0);
    m.tell(8.0);
    CHECK(m.tell(9.0) == ServoState::diverged);
    CHECK_THAT(m.reason(), Catch::Contains("best"));
  }
  {
    ConvergenceMonitor m(o);
    m.tell(1.0);
    m.tell(0, false);
    m.tell(0, false);
    CHECK(m.tell(0, false) == ServoState::failed);
    CHECK_THAT(m.reason(), Catch::Contains("unusable frames"));
  }
  {
    ConvergenceMonitor m(o);
    for (int i = 0; i < 4; ++i) m.tell(1.0);
    CHECK(m.tell(1.0) == ServoState::failed);
    CHECK_THAT(m.reason(), Catch::Contains("within 5 iterations"));
  }
  CHECK(frame_is_fresh(1000, 100, 900));
  const AdaptiveGain g;
  CHECK(g(0.0) == Approx(g.lambda_0));
  CHECK(g(1e6) == Approx(g.lambda_inf));
  CHECK(g(5.0) > g(0.5));  // rises from 0.5 near zero towards 0.9 far away
  CHECK_FALSE(frame_is_fresh(999, 100, 900));
}

TEST_CASE("settling monitor: the residual closes a window of scan time below the threshold",
          "[unit][servo]") {
  constexpr std::int64_t kMs = 1'000'000;
  SettlingOptions o;
  o.threshold_px = 0.1;
  o.window_ns = 1000 * kMs;
  o.max_ns = 5000 * kMs;
  // Frames every 400 ms of scan time, each scanned for 380 ms; converged on a frame ending at t =
  // 0.
  auto frame = [&](SettlingMonitor& m, int i, double e) {
    return m.tell(400 * kMs * i, 400 * kMs * i + 380 * kMs, e);
  };
  {  // below all along: the first frame scanned 1 s after convergence gives the residual
    SettlingMonitor m(o, 0);
    CHECK(frame(m, 1, 0.05) == SettlingState::holding);
    CHECK(frame(m, 2, 0.09) == SettlingState::holding);
    CHECK(frame(m, 3, 0.04) == SettlingState::settled);
    CHECK(m.residual_px() == 0.04);
    CHECK(m.residual_after_ms() == Approx(1200));
    CHECK(m.frames() == 3);
    CHECK(frame(m, 4, 0.5) == SettlingState::settled);  // over: later frames change nothing
    CHECK(m.residual_px() == 0.04);
  }
  {  // creep past the threshold reopens the window at the end of that frame's scan
    SettlingMonitor m(o, 0);
    CHECK(frame(m, 1, 0.05) == SettlingState::holding);
    CHECK(frame(m, 2, 0.12) == SettlingState::holding);  // window from 1180 ms
    for (int i = 3; i <= 5; ++i) CHECK(frame(m, i, 0.05) == SettlingState::holding);
    CHECK(frame(m, 6, 0.05) == SettlingState::settled);  // 2400 >= 1180 + 1000
    CHECK(m.residual_after_ms() == Approx(2400));
  }
  {  // a residual at or above the threshold does not settle; NaN counts as above
    SettlingMonitor m(o, 0);
    CHECK(frame(m, 3, 0.1) == SettlingState::holding);
    CHECK(frame(m, 6, NAN) == SettlingState::holding);
    CHECK(frame(m, 9, 0.05) == SettlingState::holding);  // 3600 < 2780 + 1000
    CHECK(frame(m, 10, 0.05) == SettlingState::settled);
    CHECK(m.residual_after_ms() == Approx(4000));
  }
  {  // it never settles within max_ns: not settled, with the last error as the residual
    SettlingMonitor m(o, 0);
    SettlingState s = SettlingState::holding;
    int i = 0;
    while (s == SettlingState::holding && i < 100) s = frame(m, ++i, 0.3);
    CHECK(s == SettlingState::not_settled);
    CHECK(i == 13);  // the first frame scanned 5 s after convergence
    CHECK(m.residual_px() == 0.3);
    CHECK_THAT(m.reason(), Catch::Contains("did not stay below 0.1 px for 1000 ms"));
  }
  SettlingOptions bad = o;
  bad.max_ns = 500 * kMs;
  CHECK_THROWS_AS(SettlingMonitor(bad, 0), std::invalid_argument);
}
