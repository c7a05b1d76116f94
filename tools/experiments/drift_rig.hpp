#pragma once
// A simulated microscope prepared like the thesis' drift runs: gold on carbon, `thesis` drift
// preset, 512x512 frames at 360 ns dwell, in focus, the histogram inside the range.
// Shared by the registration tests and tools/experiments/drift_experiments.cpp.
#include <cmath>
#include <cstdint>
#include <functional>
#include <memory>
#include <stdexcept>
#include <string>
#include <utility>

#include <opencv2/core.hpp>

#include "semservo/sim/world.hpp"

namespace semservo::experiments {

struct DriftRig {
  std::shared_ptr<sim::World> world;
  double magnification = 0;

  /// `edit` may change the configuration before the world is made (scan artefacts, noise).
  DriftRig(double mag, std::uint64_t seed, const std::function<void(sim::WorldConfig&)>& edit = {})
      : magnification(mag) {
    sim::WorldConfig c;
    c.specimen = "gold_on_carbon";
    c.seed = seed;
    c.drift = "thesis";
    c.magnification = mag;
    if (edit) edit(c);
    world = std::make_shared<sim::World>(c);
    set("width", 512);
    set("height", 512);
    set("dwell_ns", 360);
    set("focus_step", std::round(world->truth().best_focus_step));
    // Histogram inside the range, as an operator would set it (50/50 clips the grain edges).
    set("brightness", 35);
    set("contrast", 30);
  }
  void set(const char* name, double v) {
    if (auto st = world->set_param(name, v))
      throw std::runtime_error(std::string("simulator refused ") + name + ": " + st.message());
  }
  /// One frame and the true drift (px) averaged over its scan (truth before and after).
  std::pair<cv::Mat, cv::Point2d> acquire() {
    const sim::Truth a = world->truth();
    auto fr = world->acquire();
    if (!fr) throw std::runtime_error("acquire: " + fr.error().message());
    const sim::Truth b = world->truth();
    return {(*fr)->image.clone(), cv::Point2d(0.5 * (a.drift_px[0] + b.drift_px[0]),
                                              0.5 * (a.drift_px[1] + b.drift_px[1]))};
  }
  double pixel_nm() const { return world->truth().pixel_size_nm; }
};

}  // namespace semservo::experiments
