// drift-compensation through client_lib against an image server on the simulator (virtual
// clock) and a control server: the trajectory against the simulator's true drift, cancelling at
// the source by beam shift, refusal on a blank field, cancel.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

#include <catch2/catch.hpp>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "drift_truth.hpp"
#include "semservo/sim/drift.hpp"
#include "sim_tasks_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
using test::check_cancels_promptly;
using test::SimRigOptions;
using test::SimTasksRig;

namespace {

using test::read_trajectory;
using test::rms_vs_truth;
using test::Row;

std::string why(const pb::TaskResult& r) { return r.status().reason(); }

}  // namespace

TEST_CASE("drift-compensation tracks the true drift within 0.1 px RMS",
          "[integration][tasks][drift]") {
  // 256 x 256 at 2 us dwell: ~0.25 s of scan time per frame.
  SimTasksRig rig({256, 2000, "drift = \"strong\"", {}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  int progress = 0;
  auto r = tasks.run("drift-compensation", {{"frames", std::int64_t{40}}}, 60s,
                     [&](const pb::TaskProgress& p) {
                       if (p.metrics().count("dx_px")) ++progress;
                     });
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(progress == 40);
  const std::filesystem::path dir = r->run_dir();
  CHECK(std::filesystem::exists(dir / "frames/reference.tiff"));
  CHECK(std::filesystem::exists(dir / "frames/corrected_00010.tiff"));
  CHECK(std::filesystem::exists(dir / "plots/drift.png"));
  const auto rows = read_trajectory(dir / "trajectory.csv");
  REQUIRE(rows.size() == 40);
  double span = 0;
  const double rms = rms_vs_truth(rows, *r, "strong", span);
  std::printf(
      "drift-compensation: %zu frames over %.1f s, true drift up to %.2f px, RMS error %.3f px, v "
      "= (%.3f, %.3f) px/s\n",
      rows.size(), rows.back().t_s, span, rms, r->metrics().at("vx_px_per_s"),
      r->metrics().at("vy_px_per_s"));
  CHECK(span > 0.5);  // there was drift to track
  CHECK(rms <= 0.1);
}

// Cancelling at the source on a rotated scan at high magnification (strong drift: several px
// over the run). The field is held when the true image motion left after the beam shift, from the
// simulator's drift and the beam shift in force for each frame, stays small.
TEST_CASE("drift-compensation cancels drift at the source by beam shift",
          "[integration][tasks][drift]") {
  SimTasksRig rig(
      {256, 2000, "drift = \"strong\"", {{"magnification", 40000}, {"scan_rotation_deg", 30}}});
  auto c = rig.client();
  client::TaskClient tasks(*c);
  auto r = tasks.run("drift-compensation",
                     {{"frames", std::int64_t{60}}, {"cancel_at_source", true}}, 90s);
  REQUIRE(r.ok());
  INFO(why(*r));
  REQUIRE(r->state() == pb::TASK_STATE_SUCCEEDED);
  const auto rows = read_trajectory(std::filesystem::path(r->run_dir()) / "trajectory.csv");
  REQUIRE(rows.size() == 60);
  // True residual image motion: R(theta)^T (drift - beam shift) / pixel, theta the true image
  // rotation.
  const double th = rig.world().truth().image_rotation_deg * CV_PI / 180.0;
  double span = 0;
  const double rms = rms_vs_truth(rows, *r, "strong", span, th);
  sim::DriftModel truth(sim::DriftConfig::preset("strong"), 1, false);
  const double t_ref = r->metrics().at("t_ref_s"), px_um = r->metrics().at("pixel_size_nm") * 1e-3;
  double x0, y0;
  truth.displacement_nm(t_ref, x0, y0);
  double max_res = 0, sum2 = 0, max_meas_err = 0;
  for (std::size_t i = 0; i < rows.size(); ++i) {
    const Row& row = rows[i];
    double x, y;
    truth.displacement_nm(t_ref + row.t_s, x, y);
    const double ux = (x - x0) * 1e-3 - row.bsx, uy = (y - y0) * 1e-3 - row.bsy;
    const double rx = (ux * std::cos(th) + uy * std::sin(th)) / px_um,
                 ry = (-ux * std::sin(th) + uy * std::cos(th)) / px_um;
    const double res = std::hypot(rx, ry);
    max_res = std::max(max_res, res);
    if (std::getenv("SEMSERVO_TEST_VERBOSE"))
      std::printf(
          "%2zu t %.3f true residual (%.3f, %.3f) measured (%.3f, %.3f) shift (%.4f, %.4f)\n", i,
          row.t_s, rx, ry, row.rdx, row.rdy, row.bsx, row.bsy);
    sum2 += res * res;
    if (row.estimated)
      max_meas_err = std::max(max_meas_err, std::hypot(row.rdx - rx, row.rdy - ry));
  }
  const double rms_res = std::sqrt(sum2 / double(rows.size()));
  std::printf(
      "drift-compensation at source (rotation %.1f deg, pixel %.2f nm): true drift up to %.2f px "
      "over %.1f s, trajectory RMS "
      "%.3f px; true residual image motion RMS %.3f px, max %.3f px; measured residual within %.3f "
      "px "
      "of truth; response rotation %.2f deg, scale %.3f\n",
      th * 180 / CV_PI, px_um * 1e3, span, rows.back().t_s, rms, rms_res, max_res, max_meas_err,
      r->metrics().at("shift_response_rotation_deg"), r->metrics().at("shift_response_scale"));
  // Strong drift: without the beam shift the image would move by more than 10 px. On the virtual
  // clock the frames a command waits for vary with the machine's load, and each frame of latency
  // the prediction misses leaves ~0.1 px; the bound is well above that and far below the drift.
  CHECK(span > 10);
  CHECK(rms <= 0.15);
  CHECK(max_res <= 1.0);
  CHECK(rms_res <= 0.3);
  CHECK(max_meas_err <= 0.1);
  CHECK(r->metrics().at("shift_response_rotation_deg") == Approx(th * 180 / CV_PI).margin(1.0));
}

// A field of noise only: a detector whose noise (500x the default) buries the signal, at contrast
// 0. (Contrast 0 and brightness 100 alone are no blank field: 59 % of the pixels still show the
// specimen at 3.5 dB, 117 noise sigma of structure, and drift registers on them.)
TEST_CASE("drift-compensation refuses a blank field and cancels promptly",
          "[integration][tasks][drift]") {
  SECTION("blank field") {
    SimTasksRig rig({256, 2000, "drift = \"strong\"\ndetector_noise = 10", {}});
    auto c = rig.client();
    client::TaskClient tasks(*c);
    REQUIRE(c->set_param("contrast", 0).ok());
    auto r = tasks.run("drift-compensation", {{"frames", std::int64_t{10}}}, 30s);
    REQUIRE(r.ok());
    INFO(why(*r));
    CHECK(r->state() == pb::TASK_STATE_FAILED);
    CHECK_THAT(why(*r), Catch::Contains("quality gate"));
  }
  SECTION("cancel") {
    SimTasksRig rig({256, 2000, "drift = \"strong\"", {}});
    auto c = rig.client();
    client::TaskClient tasks(*c);
    check_cancels_promptly(tasks, "drift-compensation", {{"frames", std::int64_t{1000000}}},
                           1500ms);
  }
}

// The demo scores a drift estimate against the drift at its frames' scan times, asked through
// both daemons after the run (the simulated clock has moved on by then).
TEST_CASE("the truth query reports the true drift at past frame times through both daemons",
          "[integration][tasks][drift]") {
  SimTasksRig rig({128, 2000, "drift = \"strong\"", {}});
  auto c = rig.client();
  auto f = c->grab(true, 5000ms);
  REQUIRE(f.ok());
  const double t_frame = 0.5e-9 * double((*f)->header.scan_start_ns + (*f)->header.scan_end_ns);
  REQUIRE(c->grab(true, 5000ms).ok());  // the clock moves on
  v1::TruthRequest q;
  q.add_drift_at_s(t_frame);
  q.add_drift_at_s(0.0);
  auto r = c->truth(q);
  REQUIRE(r.ok());
  const auto j = nlohmann::json::parse(r->json());
  REQUIRE(j.at("drift_at").size() == 2);
  CHECK(j.at("time_s").get<double>() > t_frame);
  sim::DriftModel truth(sim::DriftConfig::preset("strong"), 1, false);
  double x, y;
  truth.displacement_nm(t_frame, x, y);
  const auto& at = j.at("drift_at")[0];
  CHECK(at.at("time_s").get<double>() == t_frame);
  CHECK(at.at("drift_nm")[0].get<double>() == Approx(x).margin(1e-9));
  CHECK(at.at("drift_nm")[1].get<double>() == Approx(y).margin(1e-9));
  CHECK(std::hypot(x, y) > 0);
  // Image pixels: the world's own conversion (no scan rotation, lens rotation at this WD).
  const double px_nm = j.at("pixel_size_nm").get<double>(),
               th = j.at("image_rotation_deg").get<double>() * CV_PI / 180.0;
  CHECK(at.at("drift_px")[0].get<double>() ==
        Approx((x * std::cos(th) + y * std::sin(th)) / px_nm));
  CHECK(at.at("drift_px")[1].get<double>() ==
        Approx((-x * std::sin(th) + y * std::cos(th)) / px_nm));
  CHECK(j.at("drift_at")[1].at("drift_nm")[0].get<double>() == 0.0);
}
