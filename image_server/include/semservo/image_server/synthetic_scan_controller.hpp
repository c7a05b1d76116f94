#pragma once
/// A simple synthetic SEM scan: a multi-scale textured specimen seen through the scan geometry
/// (magnification, scan area and step, rotation, beam shift), blurred by defocus and astigmatism,
/// with shot noise set by dwell time, probe current and averaging. Frame time is
/// dwell x frame pixels x line_repeat x frame_repeat, waited out in real time or on a virtual
/// clock.
#include <array>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <mutex>
#include <random>
#include <string>

#include <opencv2/core.hpp>

#include "semservo/core/clock.hpp"
#include "semservo/hw/scan_controller.hpp"

namespace semservo::image_server {

/// Thread safety: get/set/settings_generation/next_sequence may be called while another thread
/// is in acquire().
class SyntheticScanController final : public hw::ScanController {
 public:
  struct Options {
    bool real_time = true;
    int bit_depth = 8;
    std::uint64_t seed = 1;
    int best_focus_step = 2048;      ///< in-focus objective setting
    double defocus_nm_per_step = 4;  ///< blur radius growth per focus step away from best
  };
  explicit SyntheticScanController(Options opts);

  std::string name() const override { return "synthetic"; }
  core::Result<double> get(std::string_view name) const override;
  core::Status set(std::string_view name, double value) override;
  core::Result<core::FramePtr> acquire() override;
  std::uint64_t settings_generation() const override;
  std::uint64_t next_sequence() const override;

  /// Wakes an acquire() waiting out its scan time; it returns a cancelled error.
  void interrupt();
  /// Full-frame pixel size for the given magnification and width (212.3 um field at 512 px / mag).
  static double pixel_size_nm(double magnification, int width);
  /// Parameter defaults at power-on.
  static const std::map<std::string, double>& defaults();

 private:
  cv::Mat render(const std::map<std::string, double>& p, int w, int h, double pixel_nm,
                 std::uint64_t seq);

  const Options opts_;
  mutable std::mutex m_;
  std::map<std::string, double> params_;
  std::uint64_t generation_ = 0;
  std::uint64_t next_seq_ = 1;
  std::array<cv::Mat, 3> tiles_;  ///< periodic random textures, one per octave
  std::mt19937_64 rng_;
  core::SystemClock wall_;
  core::VirtualClock virtual_clock_;
  std::mutex sleep_m_;
  std::condition_variable sleep_cv_;
  std::atomic<bool> interrupted_{false};
};

}  // namespace semservo::image_server
