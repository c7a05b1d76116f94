#pragma once
// The scan generator (scan::ScanPlan, scan::PixelReducer) played through the simulated DAQ, for
// the tests that check its frames against the World's truth.
#include <catch2/catch.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <memory>
#include <opencv2/core.hpp>
#include <vector>

#include "semservo/scan/scan_plan.hpp"
#include "semservo/vision/scan_geometry.hpp"
#include "sim_daq_util.hpp"

namespace simdaq {

/// One frame of `s` through a SimDaq on `w`: block by block, as the external-scan backend
/// streams it.
inline cv::Mat play_plan(const std::shared_ptr<semservo::sim::World>& w,
                         const semservo::scan::ScanSettings& s,
                         const semservo::scan::FieldVolts& field = {},
                         const semservo::sim::SimDaqConfig& coils = {}) {
  using namespace semservo;
  sim::SimDaq daq(w, coils);
  REQUIRE(!daq.open());
  const hw::DaqCapabilities cap = daq.capabilities();
  scan::DaqTiming timing;
  timing.min_ao_period_ns = cap.min_ao_period_ns;
  timing.min_ai_period_ns = cap.min_ai_period_ns;
  timing.period_quantum_ns = cap.period_quantum_ns;
  timing.max_block_samples = cap.buffer_samples / 4;
  auto plan = scan::ScanPlan::make(s, field, {}, timing);
  REQUIRE(plan);
  hw::DaqStreamConfig want;
  want.ao_period_ns = plan->ao_period_ns();
  want.ai_per_ao = plan->ai_per_ao();
  want.ao_samples = plan->frame_ao_samples();
  auto cfg = daq.prepare(want);
  REQUIRE(cfg);
  REQUIRE(cfg->ao_period_ns == plan->ao_period_ns());
  scan::PixelReducer reducer(*plan, cfg->ai_range.min_v, cfg->ai_range.max_v);
  reducer.begin_frame();
  const auto ms = std::chrono::milliseconds(20000);
  std::vector<float> xy, ai;
  for (int b = 0; b < plan->blocks(); ++b) {
    xy.resize(2 * plan->block_ao_samples(b));
    plan->waveform(b, xy);
    REQUIRE(!(b == 0 ? daq.start(xy) : daq.write_ao(xy, ms)));
    ai.resize(plan->block_ao_samples(b) * static_cast<std::size_t>(plan->ai_per_ao()));
    REQUIRE(!daq.read_ai(ai, ms));
    reducer.accumulate(0, b, ai);
  }
  daq.stop();
  return reducer.finish();
}

inline std::vector<double> edges_x(const cv::Mat& img) {
  using namespace semservo;
  vision::EdgeSearch es;
  es.row0 = 16;  // the frame's first line starts from the parked beam
  std::vector<double> p;
  for (const auto& e : vision::chessboard_edges_x(img, es)) p.push_back(e.pos_px);
  return p;
}

/// The worst offset of `edges` from the `truth` edges shifted by `lag_px`, about their mean
/// offset (a uniform shift is no geometry error); at least 18 edges must match within 5 px.
inline double geometry_error_px(const std::vector<double>& truth, const std::vector<double>& edges,
                                double lag_px) {
  double worst = 0, lag_sum = 0;
  int m = 0;
  std::vector<double> off;
  for (double x : truth) {
    double best = 1e9;
    for (double e : edges)
      if (std::abs(e - x - lag_px) < std::abs(best)) best = e - x - lag_px;
    if (std::abs(best) < 5) off.push_back(best), lag_sum += best, ++m;
  }
  REQUIRE(m >= 18);
  for (double o : off) worst = std::max(worst, std::abs(o - lag_sum / m));
  return worst;
}

}  // namespace simdaq
