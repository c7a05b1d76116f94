// The simulated SEM against its ground truth: noise, focus, stage, drift, determinism, limits.
#include <catch2/catch.hpp>
#include <cmath>

#include "semservo/core/focus_curve.hpp"
#include "semservo/sim/sim_scan_controller.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simtest::acquire;
using simtest::quiet;

TEST_CASE("focus curve is monotonic with the thesis plateaus and inverts", "[unit][sim]") {
  const core::FocusCurve c;
  CHECK(c.wd_mm(0) == 50);
  CHECK(c.wd_mm(573) == Approx(50));
  CHECK(c.wd_mm(1218) == Approx(1));
  CHECK(c.wd_mm(4095) == 1);
  double prev = 1e9;
  for (int f = 573; f <= 1218; ++f) {
    const double z = c.wd_mm(f);
    CHECK(z < prev + 1e-12);
    prev = z;
    CHECK(c.step_for_wd(z) == Approx(f).margin(1e-6));
  }
  // Steep at long WD like figure 4.3: a step moves WD by ~0.4 mm near 50 mm, ~0.05 mm at 10 mm.
  CHECK(-c.slope_mm_per_step(574) == Approx(0.41).epsilon(0.1));
  CHECK(-c.slope_mm_per_step(c.step_for_wd(10)) == Approx(0.046).epsilon(0.1));
  CHECK_THROWS(core::FocusCurve(0));
}

TEST_CASE("noise std at fixed signal scales as 1/sqrt(dwell)", "[unit][sim]") {
  auto cfg = quiet("gold_on_carbon");
  cfg.bit_depth = 16;
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("contrast", 35));  // keep away from clipping
  REQUIRE_FALSE(w.set_param("magnification", 5000));
  auto noise_std = [&](double dwell) {
    REQUIRE_FALSE(w.set_param("dwell_ns", dwell));
    const cv::Mat a = simtest::to_float(acquire(w)), b = simtest::to_float(acquire(w));
    // Same scene (no drift, stage at rest), independent noise: std(a - b) / sqrt(2). Pixels are
    // selected on a + b, which is independent of a - b, in a band far from clipping.
    const cv::Mat mid = 0.5 * (a + b);
    cv::Mat mask = (mid > 20000) & (mid < 40000);
    cv::Scalar m, sd;
    cv::meanStdDev(a - b, m, sd, mask);
    return sd[0] / std::sqrt(2.0);
  };
  const double s100 = noise_std(100), s400 = noise_std(400), s1600 = noise_std(1600);
  CHECK(s100 / s400 == Approx(2.0).epsilon(0.10));
  CHECK(s400 / s1600 == Approx(2.0).epsilon(0.10));
  // ... and the true SNR grows with dwell (thesis fig. 3.13).
  REQUIRE_FALSE(w.set_param("dwell_ns", 200));
  acquire(w);
  const double snr_short = w.truth().snr_db;
  REQUIRE_FALSE(w.set_param("dwell_ns", 6400));
  acquire(w);
  CHECK(w.truth().snr_db > snr_short + 10);
}

TEST_CASE("a FEG gives a higher SNR than a tungsten gun at high magnification", "[unit][sim]") {
  auto snr = [](const char* gun) {
    auto cfg = quiet("gold_on_carbon");
    cfg.gun = gun;
    sim::World w(cfg);
    REQUIRE_FALSE(w.set_param("magnification", 40000));
    acquire(w);
    return w.truth().snr_db;
  };
  CHECK(snr("feg") > snr("tungsten") + 3);
}

TEST_CASE("blur sweep peaks at the true best focus with the depth of focus of eq. 4.2",
          "[unit][sim]") {
  auto cfg = quiet("chessboard");
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  cfg.bit_depth = 16;
  cfg.lens_hysteresis_steps = 0;
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("magnification", 300));
  REQUIRE_FALSE(w.set_param("aperture_um", 30));
  REQUIRE_FALSE(w.set_param("contrast", 30));
  const sim::Truth t0 = w.truth();
  const double best = t0.best_focus_step;
  const int n = 512;
  // Sharpness (normalised variance) over integer focus steps around the truth.
  int arg = 0;
  double top = -1;
  std::vector<double> ref_spec;
  struct Pt {
    double dwd_um, var;
  };
  std::vector<Pt> pts;
  const int fb = static_cast<int>(std::lround(best));
  REQUIRE_FALSE(w.set_param("focus_step", fb));
  ref_spec = simtest::radial_power(acquire(w));
  for (int f = fb - 60; f <= fb + 60; f += 3) {
    REQUIRE_FALSE(w.set_param("focus_step", f));
    const cv::Mat img = acquire(w);
    const double s = simtest::normalized_variance(simtest::to_float(img));
    if (s > top) top = s, arg = f;
    if (std::abs(f - fb) >= 15) {
      const double dvar =
          simtest::extra_blur_variance(simtest::radial_power(img), ref_spec, n, 0.004, 0.5);
      const double dwd_um = (w.focus_curve().wd_mm(f) - w.focus_curve().wd_mm(fb)) * 1e3;
      pts.push_back({dwd_um, dvar});
    }
  }
  CHECK(std::abs(arg - best) <= 1.5);
  // Defocus disc diameter b = 4 sigma = 2 alpha |dWD|  ->  alpha from a least-squares fit.
  double sxy = 0, sxx = 0;
  const double p_um = t0.pixel_size_nm * 1e-3;
  for (const Pt& q : pts) {
    const double b_um = 4 * std::sqrt(std::max(q.var, 0.0)) * p_um;
    sxy += std::abs(q.dwd_um) * b_um, sxx += q.dwd_um * q.dwd_um;
  }
  const double alpha_meas = 0.5 * sxy / sxx;
  const double dof_meas_um = p_um / alpha_meas;                                // D = delta / alpha
  const double dof_formula_um = 2 * p_um * t0.focal_plane_wd_mm * 1e3 / 30.0;  // eq. 4.2, A = 30 um
  INFO("measured D " << dof_meas_um << " um, formula " << dof_formula_um << " um");
  CHECK(dof_meas_um == Approx(dof_formula_um).epsilon(0.20));
  CHECK(t0.depth_of_focus_um == Approx(dof_formula_um).epsilon(0.01));
}

TEST_CASE("far out of focus the image is dark and noisy", "[unit][sim]") {
  sim::World w(quiet("chessboard"));
  const double sharp_mean = cv::mean(acquire(w))[0];
  const double sharp_snr = w.truth().snr_db;
  REQUIRE_FALSE(w.set_param("focus_step", 10));
  const double far_mean = cv::mean(acquire(w))[0];
  CHECK(far_mean < 0.8 * sharp_mean);
  CHECK(w.truth().snr_db < sharp_snr - 10);
}

TEST_CASE("a 10 um stage move shifts the image by 10 um / pixel size along the rotated axis",
          "[unit][sim]") {
  const double rotation = GENERATE(0.0, 30.0);
  auto cfg = quiet("microparts");
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("magnification", 800));
  REQUIRE_FALSE(w.set_param("scan_rotation_deg", rotation));
  double v = 20;
  w.set_stage_voltage_v(0, v);
  w.advance_time_s(2);
  const auto s0a = w.true_stage_um();
  const cv::Mat a = acquire(w);
  const auto s0b = w.true_stage_um();
  // Climb the ascending branch until the true stage has moved 10 um (truth closes the loop).
  for (int it = 0; it < 4; ++it) {
    v += (10 - (w.true_stage_um()[0] - s0b[0])) / 0.67;
    w.set_stage_voltage_v(0, v);
    w.advance_time_s(1);
  }
  const auto s1a = w.true_stage_um();
  const cv::Mat b = acquire(w);
  const auto s1b = w.true_stage_um();
  const double dx = 0.5 * (s1a[0] + s1b[0]) - 0.5 * (s0a[0] + s0b[0]);
  const double dy = 0.5 * (s1a[1] + s1b[1]) - 0.5 * (s0a[1] + s0b[1]);
  REQUIRE(dx == Approx(10).epsilon(0.01));
  const sim::Truth t = w.truth();
  const double p_um = t.pixel_size_nm * 1e-3;
  const cv::Point2d sh = simtest::shift_between(a, b);
  const double expected_px = std::hypot(dx, dy) / p_um;
  INFO("scan rotation " << rotation << ": shift " << sh << ", expected " << expected_px << " px");
  CHECK(std::hypot(sh.x, sh.y) == Approx(expected_px).epsilon(0.01));
  // The stage x axis appears at the stage rotation minus the image rotation.
  const double ang = std::atan2(sh.y, sh.x) * 180 / M_PI;
  CHECK(ang == Approx(t.stage_rotation_deg - t.image_rotation_deg).margin(0.3));
}

TEST_CASE("piezo hysteresis loop of a full sweep is 10-15 % of the range, different per axis",
          "[unit][sim]") {
  sim::World w(quiet("gold_on_carbon"));
  std::array<double, 3> width{};
  for (int axis = 0; axis < 3; ++axis) {
    std::vector<double> up, down;
    for (int v = -20; v <= 130; ++v) {
      w.set_stage_voltage_v(axis, v);
      w.advance_time_s(0.02);
      up.push_back(w.true_stage_um()[axis]);
    }
    for (int v = 130; v >= -20; --v) {
      w.set_stage_voltage_v(axis, v);
      w.advance_time_s(0.02);
      down.push_back(w.true_stage_um()[axis]);
    }
    std::reverse(down.begin(), down.end());
    double gap = 0;
    for (std::size_t i = 0; i < up.size(); ++i) gap = std::max(gap, down[i] - up[i]);
    const double range = *std::max_element(up.begin(), up.end()) - up.front();
    CHECK(range == Approx(100).epsilon(0.08));
    width[axis] = gap / range;
    CHECK(width[axis] >= 0.10);
    CHECK(width[axis] <= 0.15);
  }
  CHECK(std::abs(width[0] - width[1]) > 0.005);
}

TEST_CASE("piezo creep is logarithmic and settling is short", "[unit][sim]") {
  sim::PiezoStage st;
  st.command(0, 60, 0);
  const double y1ms = st.displacement_um(0, 1'000'000);
  const double y0_1 = st.displacement_um(0, 100'000'000), y1 = st.displacement_um(0, 1'000'000'000);
  const double y10 = st.displacement_um(0, 10'000'000'000),
               y100 = st.displacement_um(0, 100'000'000'000);
  CHECK(y1ms < 0.4 * y0_1);                               // 3 ms settling
  CHECK((y10 - y1) == Approx(y100 - y10).epsilon(0.15));  // same gain per decade
  CHECK((y100 - y10) / y0_1 == Approx(0.015).epsilon(0.3));
}

TEST_CASE("thesis drift preset reproduces table 3.8 at 10,000x", "[unit][sim]") {
  auto cfg = quiet("gold_on_carbon");
  cfg.drift = "thesis";
  sim::World w(cfg);
  REQUIRE(w.get_param("magnification").value() == 10000);
  const cv::Mat ref = acquire(w);
  const double t_ref = w.now_ns() * 1e-9;
  double sx = 0, sy = 0, st2 = 0;
  for (int k = 1; k <= 10; ++k) {
    w.advance_time_s(30 - (w.now_ns() * 1e-9 - t_ref - 30 * (k - 1)));
    const cv::Point2d d = simtest::shift_between(ref, acquire(w));
    sx += k * d.x, sy += k * d.y, st2 += k * k;
  }
  const double vx = sx / st2, vy = sy / st2;  // px per 30 s, line through the origin
  INFO("drift " << vx << ", " << vy << " px per 30 s");
  CHECK(vx == Approx(-1.51).margin(0.2));
  CHECK(vy == Approx(1.0).margin(0.2));
  CHECK(std::hypot(w.truth().drift_px[0], w.truth().drift_px[1]) > 15);
}

TEST_CASE("renders are deterministic for a seed and differ between seeds", "[unit][sim]") {
  auto cfg = quiet("gold_on_carbon");
  cfg.drift = "thesis";
  sim::World a(cfg), b(cfg);
  cfg.seed = 8;
  sim::World c(cfg);
  for (int i = 0; i < 2; ++i) {
    const cv::Mat ia = acquire(a), ib = acquire(b), ic = acquire(c);
    CHECK(cv::norm(ia, ib, cv::NORM_INF) == 0);
    CHECK(cv::norm(ia, ic, cv::NORM_L1) > 0);
  }
  CHECK(a.truth_json() == b.truth_json());
}

TEST_CASE("impossible parameters are refused and change nothing", "[unit][sim]") {
  auto w = std::make_shared<sim::World>(quiet("chessboard"));
  sim::SimScanController sc(w);
  const auto gen = sc.settings_generation();
  const double mag = sc.get("magnification").value();
  struct Bad {
    const char* name;
    double v;
    const char* says;
  };
  for (const Bad& b : {Bad{"dwell_ns", -5, "dwell_ns"}, Bad{"magnification", 0, "magnification"},
                       Bad{"width", 20000, "width"}, Bad{"aperture_um", 40, "aperture_um"},
                       Bad{"focus_step", 12.5, "whole"}, Bad{"bit_depth", 12, "bit_depth"},
                       Bad{"no_such", 1, "no_such"}}) {
    const auto st = sc.set(b.name, b.v);
    INFO(b.name);
    REQUIRE(st);
    CHECK(st.message().find(b.says) != std::string::npos);
  }
  REQUIRE_FALSE(sc.set("scan_w", 256));
  const auto st = sc.set("scan_x", 400);  // 400 + 256 > 512
  REQUIRE(st);
  CHECK(st.message().find("scan_x") != std::string::npos);
  CHECK(sc.get("scan_x").value() == 0);
  CHECK(sc.get("magnification").value() == mag);
  CHECK(sc.settings_generation() == gen + 1);
  CHECK(sc.get("nope").error().code == core::make_error_code(core::Errc::not_found));
}

TEST_CASE("every settable parameter acts on the frame", "[unit][sim]") {
  auto w = std::make_shared<sim::World>(quiet("chessboard"));
  sim::SimScanController sc(w);
  const cv::Mat base = acquire(*w);
  struct P {
    const char* name;
    double v;
  };
  for (const P& p :
       {P{"magnification", 1500}, P{"focus_step", 700}, P{"wd_mm", 12}, P{"dwell_ns", 2000},
        P{"scan_rotation_deg", 30}, P{"brightness", 70}, P{"contrast", 70}, P{"beam_kv", 2},
        P{"probe_current_pa", 2000}, P{"aperture_um", 100}, P{"stigmator_x", 60},
        P{"stigmator_y", -60}, P{"beam_shift_x_um", 20}, P{"beam_shift_y_um", -20},
        P{"line_repeat", 4}, P{"frame_repeat", 4}}) {
    auto w2 = std::make_shared<sim::World>(quiet("chessboard"));
    sim::SimScanController sc2(w2);
    REQUIRE_FALSE(sc2.set(p.name, p.v));
    CHECK(sc2.get(p.name).value() == Approx(p.v));
    const auto f = sc2.acquire();
    REQUIRE(f);
    INFO(p.name);
    CHECK(cv::norm((*f)->image, base, cv::NORM_L1) > 0.01 * base.total());
  }
  // Size, reduced area and bit depth shape the frame; eq. 2.2 sets its duration.
  REQUIRE_FALSE(sc.set("width", 256));
  REQUIRE_FALSE(sc.set("height", 128));
  REQUIRE_FALSE(sc.set("scan_x", 16));
  REQUIRE_FALSE(sc.set("scan_w", 64));
  REQUIRE_FALSE(sc.set("scan_h", 32));
  REQUIRE_FALSE(sc.set("bit_depth", 16));
  REQUIRE_FALSE(sc.set("dwell_ns", 1000));
  const auto t0 = w->now_ns();
  const auto f = sc.acquire();
  REQUIRE(f);
  const auto& h = (*f)->header;
  CHECK((*f)->image.cols == 64);
  CHECK((*f)->image.rows == 32);
  CHECK((*f)->image.type() == CV_16UC1);
  CHECK(h.bit_depth == 16);
  const double t_frame = 32.0 * 64 * 1000 + 31 * w->config().line_dead_ns;
  CHECK(h.scan_end_ns - h.scan_start_ns == Approx(t_frame).margin(1));
  CHECK(w->now_ns() - t0 == Approx(t_frame).margin(1));
  CHECK(h.pixel_size_nm == Approx(212.3e3 / 1000 * 2).epsilon(1e-9));  // 256 px wide at 1000x
  CHECK(h.sequence + 1 == sc.next_sequence());
}

TEST_CASE("truth json carries the fields the CLI prints", "[unit][sim]") {
  sim::World w(quiet("microparts"));
  acquire(w);
  const std::string j = w.truth_json();
  for (const char* k : {"\"best_focus_step\"", "\"wd_mm\"", "\"stage_um\"", "\"drift_px\"",
                        "\"pixel_size_nm\"", "\"snr_db\""})
    CHECK(j.find(k) != std::string::npos);
  const cv::Mat hm = w.true_height_map_um();
  double mn, mx;
  cv::minMaxLoc(hm, &mn, &mx);
  CHECK(mn == 0);
  CHECK((mx == Approx(2.5) || mx == Approx(20)));
}

TEST_CASE("specimens render alias-free: a frame equals a finer frame of the same field, binned",
          "[unit][sim]") {
  for (const char* specimen : {"gold_on_carbon", "chessboard", "microparts"}) {
    for (const double mag : {200.0, 3000.0, 30000.0}) {
      auto cfg = quiet(specimen);
      cfg.shot_noise = false;
      cfg.detector_noise = 0;
      cfg.bit_depth = 16;
      sim::World coarse(cfg), fine(cfg);
      REQUIRE_FALSE(coarse.set_param("magnification", mag));
      REQUIRE_FALSE(coarse.set_param("width", 256));
      REQUIRE_FALSE(coarse.set_param("height", 256));
      REQUIRE_FALSE(fine.set_param("magnification", mag));  // same field, half the pixel size
      REQUIRE_FALSE(fine.set_param("width", 512));
      REQUIRE_FALSE(fine.set_param("height", 512));
      REQUIRE_FALSE(coarse.set_param("contrast", 30));
      REQUIRE_FALSE(fine.set_param("contrast", 30));
      const cv::Mat c = simtest::to_float(acquire(coarse));
      cv::Mat f;
      cv::resize(simtest::to_float(acquire(fine)), f, c.size(), 0, 0, cv::INTER_AREA);
      // Point-sampled detail finer than the coarse pixel would decorrelate the two.
      cv::Mat cc, ff;
      cv::GaussianBlur(c, cc, cv::Size(0, 0), 1.0);
      cv::GaussianBlur(f, ff, cv::Size(0, 0), 1.0);
      cv::Scalar mc, sc, mf, sf;
      cv::meanStdDev(cc, mc, sc);
      cv::meanStdDev(ff, mf, sf);
      const double corr = cv::mean((cc - mc[0]).mul(ff - mf[0]))[0] / (sc[0] * sf[0]);
      INFO(specimen << " at " << mag << "x: correlation " << corr);
      CHECK(corr > 0.95);
      CHECK(mc[0] == Approx(mf[0]).epsilon(0.03));
    }
  }
}
