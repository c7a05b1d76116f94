// The scan generator (scan::ScanPlan, scan::PixelReducer) played through the simulated DAQ:
// the frame it reduces has the World's geometry, to <= 0.1 px across the line with a run-up
// settle chosen by the calibration, and its first columns compressed with a hold settle.
#include <catch2/catch.hpp>

#include <chrono>
#include <cmath>

#include "semservo/scan/scan_plan.hpp"
#include "semservo/vision/scan_geometry.hpp"
#include "sim_daq_plan_util.hpp"

using namespace semservo;
using simdaq::edges_x;
using simdaq::play_plan;

TEST_CASE("SimDaq plays scan::ScanPlan: geometry with a run-up settle, compression with a hold",
          "[sim][simdaq][scan]") {
  const sim::SimDaqConfig coils;  // tau 20 us
  simdaq::Raster r;
  r.w = r.h = 512;
  const auto truth = edges_x(simdaq::world_frame(*simdaq::rig(false), r));
  scan::ScanSettings s;
  s.dwell_ns = 1000;
  s.bit_depth = 16;
  const int n = vision::settle_samples_for(coils.coil_tau_ns, s.dwell_ns, r.w, 0.05);
  s.settle_ns = n * s.dwell_ns;
  s.frame_settle_ns = 200'000;
  const double lag_px = coils.coil_tau_ns / s.dwell_ns;  // the uniform steady lag (~tau / T)
  auto worst_error = [&](const std::vector<double>& edges) {
    return simdaq::geometry_error_px(truth, edges, lag_px);
  };
  s.settle_run_up = true;
  const double err_run_up = worst_error(edges_x(play_plan(simdaq::rig(), s)));
  s.settle_run_up = false;
  const double err_hold = worst_error(edges_x(play_plan(simdaq::rig(), s)));
  WARN("ScanPlan through the sim DAQ, settle " << n << " samples: geometry error " << err_run_up
                                               << " px with a run-up, " << err_hold
                                               << " px with a hold");
  CHECK(err_run_up <= 0.1);
  CHECK(err_hold > 1.0);
}
