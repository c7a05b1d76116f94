#pragma once
// Drives an autofocus law against the simulated SEM the way a control-server task will: set the
// focus step, scan a frame that started after the step took effect, score it (sharpness in an
// ROI, SNR), observe. Search-mode frames use a reduced scan area and a faster dwell.
// Shared by the focus tests and tools/experiments/focus_experiments.cpp.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/control/autofocus.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::experiments {

struct FocusRigOptions {
  vision::SharpnessFunction function = vision::SharpnessFunction::normalized_variance;
  cv::Rect roi{};                    ///< in full-frame pixels; empty = whole frame
  int search_area_px = 256;          ///< side of the centred reduced area in search mode (0 = full)
  double search_dwell_factor = 0.5;  ///< dwell multiplier in search mode
  std::string snr_method;            ///< vision::SnrOptions::method ("" = most accurate)
};

class FocusRig {
 public:
  FocusRig(std::shared_ptr<sim::World> world, FocusRigOptions options = {})
      : world_(std::move(world)), opt_(options) {
    normal_dwell_ns_ = value("dwell_ns");
    width_ = static_cast<int>(value("width"));
    height_ = static_cast<int>(value("height"));
  }

  /// One frame at `step`: what the law observes.
  control::FocusSample probe(int step, control::ScanMode mode) {
    const bool search = mode == control::ScanMode::search && opt_.search_area_px > 0 &&
                        opt_.search_area_px < std::min(width_, height_);
    cv::Rect area(0, 0, width_, height_);
    if (search)
      area = cv::Rect((width_ - opt_.search_area_px) / 2, (height_ - opt_.search_area_px) / 2,
                      opt_.search_area_px, opt_.search_area_px);
    set("scan_w", 0);  // widen first so that the offsets stay valid
    set("scan_h", 0);
    set("scan_x", search ? area.x : 0);
    set("scan_y", search ? area.y : 0);
    set("scan_w", search ? area.width : 0);
    set("scan_h", search ? area.height : 0);
    set("dwell_ns", search ? normal_dwell_ns_ * opt_.search_dwell_factor : normal_dwell_ns_);
    set("focus_step", step);
    const std::uint64_t generation = world_->settings_generation();
    core::FramePtr frame;
    for (int tries = 0; tries < 4; ++tries) {  // never score a frame scanned before the command
      auto r = world_->acquire();
      if (!r) throw std::runtime_error("acquire: " + r.error().message());
      ++frames_;
      frame = *r;
      if (frame->header.settings_generation >= generation && frame->header.focus_step == step)
        break;
      frame.reset();
    }
    if (!frame) throw std::runtime_error("no frame carried focus step " + std::to_string(step));
    last_image_ = frame->image;
    cv::Rect roi = opt_.roi.area() > 0 ? (opt_.roi & area) : area;
    roi -= area.tl();
    roi &= cv::Rect(0, 0, frame->image.cols, frame->image.rows);
    if (roi.area() <= 0) roi = cv::Rect(0, 0, frame->image.cols, frame->image.rows);
    vision::SnrOptions so;
    so.method = opt_.snr_method;
    so.roi = roi;
    const auto snr = vision::estimate_snr(frame->image, so);
    return {step, vision::sharpness(frame->image, opt_.function, roi), snr.snr_db};
  }

  control::FocusProbe as_probe() {
    return [this](int step, control::ScanMode mode) { return probe(step, mode); };
  }

  /// Runs a law to the end and times it (simulated and wall).
  struct Run {
    control::AutofocusResult result;
    double sim_s = 0, wall_s = 0;
    int frames_scanned = 0;
  };
  Run run(control::AutofocusLaw& law) {
    const auto t0 = std::chrono::steady_clock::now();
    const std::int64_t s0 = world_->now_ns();
    const int f0 = frames_;
    Run out;
    out.result = control::run_autofocus(law, as_probe());
    out.sim_s = (world_->now_ns() - s0) * 1e-9;
    out.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    out.frames_scanned = frames_ - f0;
    restore();
    return out;
  }

  /// Back to the full frame and the normal dwell.
  void restore() {
    set("scan_w", 0);
    set("scan_h", 0);
    set("scan_x", 0);
    set("scan_y", 0);
    set("dwell_ns", normal_dwell_ns_);
  }

  const cv::Mat& last_image() const { return last_image_; }
  int frames() const { return frames_; }
  sim::World& world() { return *world_; }

 private:
  double value(const char* name) const {
    auto r = world_->get_param(name);
    if (!r) throw std::runtime_error(std::string(name) + ": " + r.error().message());
    return *r;
  }
  void set(const char* name, double v) {
    if (auto st = world_->set_param(name, v))
      throw std::runtime_error(std::string("set ") + name + ": " + st.message());
  }

  std::shared_ptr<sim::World> world_;
  FocusRigOptions opt_;
  double normal_dwell_ns_ = 360;
  int width_ = 512, height_ = 512;
  cv::Mat last_image_;
  int frames_ = 0;
};

/// The thesis' operating point: a world with `specimen` at `magnification`, 512 x 512.
inline std::shared_ptr<sim::World> make_world(const std::string& specimen, double magnification,
                                              std::uint64_t seed = 1, double dwell_ns = 360) {
  sim::WorldConfig cfg;
  cfg.specimen = specimen;
  cfg.seed = seed;
  cfg.drift = "none";
  auto w = std::make_shared<sim::World>(cfg);
  auto set = [&](const char* n, double v) {
    if (auto st = w->set_param(n, v))
      throw std::runtime_error(std::string("set ") + n + ": " + st.message());
  };
  set("width", 512);
  set("height", 512);
  set("magnification", magnification);
  set("dwell_ns", dwell_ns);
  return w;
}

/// A focus stack taken from wd_hi_um down to wd_lo_um every step_um, each working distance
/// rounded to its nearest focus step; a step that lands on the previous image's WD is skipped.
struct WdStack {
  std::vector<cv::Mat> images;
  std::vector<double> wd_um;  ///< the WD each image was taken at
};

inline WdStack take_wd_stack(FocusRig& rig, const core::FocusCurve& fc, double wd_hi_um,
                             double wd_lo_um, double step_um) {
  WdStack st;
  for (double wd = wd_hi_um; wd >= wd_lo_um - 1; wd -= step_um) {
    const int f = static_cast<int>(std::lround(fc.step_for_wd(wd / 1000)));
    if (!st.wd_um.empty() && std::abs(fc.wd_mm(f) * 1000 - st.wd_um.back()) < 1) continue;
    rig.probe(f, control::ScanMode::normal);
    st.images.push_back(rig.last_image().clone());
    st.wd_um.push_back(fc.wd_mm(f) * 1000);
  }
  return st;
}

/// A shape-from-focus result against the world's truth, compared as focal working distances:
/// the truth is in focus at WD = specimen WD - height.
struct ShapeError {
  double wd_max_um = 0;  ///< the stack's largest WD, where the estimated height is zero
  cv::Mat wd_true_um, wd_est_um;
  double rms_all_um = 0;    ///< over the whole field
  double rms_valid_um = 0;  ///< where the focus measure was valid
};

inline ShapeError shape_error(const sim::World& w, const vision::ShapeFromFocusResult& res,
                              const std::vector<double>& wd_um) {
  ShapeError e;
  const cv::Mat h_true = w.true_height_map_um();
  e.wd_max_um = *std::max_element(wd_um.begin(), wd_um.end());
  e.wd_true_um = w.config().specimen_wd_mm * 1000 - h_true;
  e.wd_est_um = e.wd_max_um - res.height_um;
  cv::Mat diff = e.wd_est_um - e.wd_true_um;
  e.rms_all_um = std::sqrt(cv::mean(diff.mul(diff))[0]);
  e.rms_valid_um = std::sqrt(cv::mean(diff.mul(diff), res.valid)[0]);
  return e;
}

}  // namespace semservo::experiments
