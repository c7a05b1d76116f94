// Simulator time effects, fault plans, configuration files and the device-facing API.
#include <catch2/catch.hpp>
#include <cmath>
#include <thread>

#include "semservo/sim/sim_scan_controller.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simtest::acquire;
using simtest::quiet;

TEST_CASE("beam current after filament switch-on rises, dips and settles within ~50 min",
          "[unit][sim]") {
  auto cfg = quiet("gold_on_carbon");
  cfg.filament_on_s = 0;
  sim::World w(cfg);
  const double set = w.get_param("probe_current_pa").value();
  std::vector<double> i_min;
  for (int m = 0; m <= 60; ++m) {
    i_min.push_back(w.truth().beam_current_pa / set);
    w.advance_time_s(60);  // fast-forward one minute
  }
  CHECK(i_min[0] == 0);
  CHECK(i_min[5] > i_min[1]);               // rise
  CHECK(i_min[8] < i_min[5]);               // dip
  CHECK(i_min[30] > i_min[12]);             // slow growth
  CHECK(std::abs(i_min[50] - 1.0) < 0.01);  // stable after 50 min
  CHECK(std::abs(i_min[35] - 1.0) > 0.01);  // ... but not much earlier
  // The image brightness follows the emission.
  sim::World cold(cfg);
  cold.advance_time_s(8 * 60);
  const double m_dip = cv::mean(acquire(cold))[0];
  cold.advance_time_s(50 * 60);
  CHECK(cv::mean(acquire(cold))[0] > m_dip + 2);
}

TEST_CASE("a stage moving during the scan distorts the raster (thesis fig. 5.1)", "[unit][sim]") {
  auto cfg = quiet("microparts");
  cfg.stage.settle_ms = 250;  // slow settling: the move spans the frame
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("magnification", 800));
  const cv::Mat still = acquire(w);
  w.advance_time_s(1);
  const double y0 = w.true_stage_um()[1];
  w.set_stage_voltage_v(1, -12);  // a few um along y, settling over the frame
  const cv::Mat moving = acquire(w);
  const double y_end = w.true_stage_um()[1] - y0;
  // Top and bottom bands moved by different amounts: the frame is stretched, not shifted.
  const cv::Rect top(0, 40, 512, 128), bottom(0, 344, 512, 128);
  const double top_dy = simtest::shift_between(still(top), moving(top)).y;
  const double bot_dy = simtest::shift_between(still(bottom), moving(bottom)).y;
  const double p_um = w.truth().pixel_size_nm * 1e-3;
  INFO("top " << top_dy << " px, bottom " << bot_dy << " px, final " << y_end / p_um << " px");
  CHECK(top_dy > 0);
  CHECK(bot_dy - top_dy > 3);
  CHECK(bot_dy < y_end / p_um);
}

TEST_CASE("fault plan: frozen frames, dropped link, brightness ramp, dead stage, vibration",
          "[unit][sim]") {
  auto plan = sim::FaultPlan::from_toml_string(R"(
drop_connection_after_frames = 4
[[freeze]]
from_frame = 1
count = 2
[[ramp]]
param = "brightness"
start_s = 2
duration_s = 0
delta = 25
[[stage_noop]]
start_s = 0
end_s = 1e9
[[vibration]]
start_s = 0
duration_s = 1e9
amplitude_nm = 400
frequency_hz = 60
)");
  REQUIRE(plan);
  auto cfg = quiet("chessboard");
  cfg.faults = *plan;
  sim::World w(cfg);
  const auto f0 = w.acquire();
  const auto f1 = w.acquire();
  const auto f2 = w.acquire();
  REQUIRE((f0 && f1 && f2));
  CHECK(cv::norm((*f0)->image, (*f1)->image, cv::NORM_INF) == 0);
  CHECK(cv::norm((*f0)->image, (*f2)->image, cv::NORM_INF) == 0);
  CHECK((*f2)->header.sequence == 2);
  CHECK_FALSE(w.connection_should_drop());
  const auto f3 = w.acquire();
  CHECK(cv::norm((*f0)->image, (*f3)->image, cv::NORM_L1) > 0);
  CHECK(w.connection_should_drop());
  // Brightness step at 2 s.
  const double before = cv::mean((*f3)->image)[0];
  w.advance_time_s(3);
  CHECK(cv::mean(acquire(w))[0] > before + 30);
  // The stage ignores commands; the readback still shows the command.
  w.set_stage_voltage_v(0, 100);
  w.advance_time_s(1);
  CHECK(w.true_stage_um()[0] == Approx(0).margin(1e-9));
  CHECK(w.stage_voltage_v(0) == 100);
  // Vibration (0.4 um at 60 Hz, 1.9 px at 1000x) shears the lines of a frame.
  auto cfg2 = quiet("chessboard");
  cfg2.faults.vibrations = plan->vibrations;
  sim::World shaky(cfg2), calm(quiet("chessboard"));
  CHECK(cv::norm(acquire(shaky), acquire(calm), cv::NORM_L1) > 2.0 * 512 * 512);
}

TEST_CASE("fault plan and world config errors name the key and the value", "[unit][sim]") {
  auto r1 = sim::FaultPlan::from_toml_string("[[ramp]]\nparam = \"focus\"\n");
  REQUIRE_FALSE(r1);
  CHECK(r1.error().message().find("focus") != std::string::npos);
  auto r2 = sim::FaultPlan::from_toml_string("bogus = 1\n");
  REQUIRE_FALSE(r2);
  CHECK(r2.error().message().find("bogus") != std::string::npos);
  auto r3 = sim::WorldConfig::from_toml_string("specimen = \"cheese\"\n");
  REQUIRE_FALSE(r3);
  CHECK(r3.error().message().find("cheese") != std::string::npos);
  auto r4 = sim::WorldConfig::from_toml_string("[sim]\nstage_rotation_deg = 90\n");
  REQUIRE_FALSE(r4);
  CHECK(r4.error().message().find("stage_rotation_deg") != std::string::npos);
  auto r5 = sim::WorldConfig::from_toml_string("seed = \"x\"\n");
  REQUIRE_FALSE(r5);
  CHECK(r5.error().message().find("seed") != std::string::npos);
  auto r6 = sim::WorldConfig::from_toml_string("this is not toml");
  REQUIRE_FALSE(r6);
  auto ok = sim::WorldConfig::from_toml_string(R"(
[sim]
specimen = "microparts"
seed = 42
drift = "strong"
gun = "feg"
[sim.stage]
loop_width = [0.11, 0.12, 0.13]
[sim.faults]
drop_connection_after_frames = 10
)");
  REQUIRE(ok);
  CHECK(ok->specimen == "microparts");
  CHECK(ok->seed == 42);
  CHECK(ok->gun == "feg");
  CHECK(ok->stage.loop_width[2] == 0.13);
  CHECK(*ok->faults.drop_connection_after_frames == 10);
  CHECK_FALSE(sim::World::create(*ok).value()->connection_should_drop());
  auto missing = sim::WorldConfig::from_toml_file("/nonexistent/sim.toml");
  REQUIRE_FALSE(missing);
  CHECK(missing.error().message().find("/nonexistent/sim.toml") != std::string::npos);
}

TEST_CASE("depth from focus: gripper and parts focus at steps some millimetres apart",
          "[unit][sim]") {
  sim::World w(quiet("gripper_over_parts"));
  const cv::Mat hm = w.true_height_map_um();
  // Gripper fingers are 3 mm above the parts: their truth regions give distinct best steps.
  cv::Mat finger = hm > 1000;
  REQUIRE(cv::countNonZero(finger) > 1000);
  const cv::Rect fr = cv::boundingRect(finger);
  const cv::Rect roi(fr.x + 2, fr.y + fr.height / 2, 20, 60);  // on the left finger only
  const double f_grip = w.best_focus_step_for_region(roi);
  // The sharpness window straddles the finger's outer edge (texture alone is too faint).
  const cv::Rect edge(fr.x - 12, fr.y + fr.height / 2, 40, 100);
  REQUIRE_FALSE(w.set_param("dwell_ns", 3000));
  const double f_parts = w.best_focus_step_for_region(cv::Rect(400, 20, 100, 100));
  CHECK(w.focus_curve().wd_mm(f_parts) - w.focus_curve().wd_mm(f_grip) ==
        Approx(3.0).epsilon(0.01));
  // A sharpness sweep over the finger window peaks at the gripper's truth step.
  double best = -1;
  int arg = 0;
  for (int f = static_cast<int>(f_grip) - 12; f <= static_cast<int>(f_grip) + 12; f += 2) {
    REQUIRE_FALSE(w.set_param("focus_step", f));
    const double s = simtest::normalized_variance(simtest::to_float(acquire(w)(edge)));
    if (s > best) best = s, arg = f;
  }
  CHECK(std::abs(arg - f_grip) <= 2.5);
}

TEST_CASE("stigmators cancel the astigmatism", "[unit][sim]") {
  auto cfg = quiet("gold_on_carbon");
  cfg.astig_x_um = 80;  // line foci 80 um apart
  cfg.shot_noise = false;
  sim::World w(cfg);  // 10,000x: the split blurs by several pixels
  const double s_astig = simtest::normalized_variance(simtest::to_float(acquire(w)));
  REQUIRE_FALSE(w.set_param("stigmator_x", -80));  // doubles the split
  const double s_worse = simtest::normalized_variance(simtest::to_float(acquire(w)));
  REQUIRE_FALSE(w.set_param("stigmator_x", 80 / cfg.stigmator_um_per_pct));
  const double s_corr = simtest::normalized_variance(simtest::to_float(acquire(w)));
  CHECK(s_corr > 1.2 * s_astig);
  CHECK(s_worse < 0.9 * s_astig);
}

TEST_CASE("device API is thread-safe while frames render, gripper and manipulator act",
          "[unit][sim]") {
  auto w = std::make_shared<sim::World>(quiet("gripper_over_parts"));
  sim::SimScanController sc(w);
  std::thread t([&] {
    for (int i = 0; i < 200; ++i) {
      w->set_stage_voltage_v(i % 3, -20 + i % 150);
      (void)w->stage_voltage_v(i % 3);
      w->move_manipulator_steps(i % 2, 1);
      (void)w->truth();
    }
  });
  for (int i = 0; i < 3; ++i) REQUIRE(sc.acquire());
  t.join();
  const auto g0 = w->truth().gripper_um;
  w->move_manipulator_steps(0, 200);
  CHECK(w->truth().gripper_um[0] - g0[0] == Approx(10.0));
  w->set_gripper_voltage_v(150);
  CHECK(w->truth().gripper_opening_um == Approx(0).margin(1e-9));
  CHECK(w->gripper_force_sensor_v() == 0);  // still 3 mm above the parts
}

TEST_CASE("real-time mode paces frames by the scan time", "[unit][sim]") {
  auto cfg = quiet("chessboard");
  cfg.real_time = true;
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("width", 128));
  REQUIRE_FALSE(w.set_param("height", 128));
  REQUIRE_FALSE(w.set_param("dwell_ns", 2000));
  const auto t0 = std::chrono::steady_clock::now();
  auto f = w.acquire();
  const double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  REQUIRE(f);
  const double scan_s = ((*f)->header.scan_end_ns - (*f)->header.scan_start_ns) * 1e-9;
  CHECK(dt >= scan_s * 0.98);
  CHECK(dt < scan_s + 0.5);
  // Real-time headers are wall-clock (system clock) nanoseconds.
  const auto wall_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                           std::chrono::system_clock::now().time_since_epoch())
                           .count();
  CHECK(std::abs(static_cast<double>(wall_ns - (*f)->header.scan_end_ns)) < 0.5e9);
  w.interrupt();
  CHECK(w.acquire().error().code == core::make_error_code(core::Errc::cancelled));
}
