#pragma once
/// Frames as they travel through semservo: immutable once published, carrying their provenance.
#include <cstdint>
#include <memory>

#include <opencv2/core.hpp>

namespace semservo::core {

/// Stage position commanded at scan time, in micrometres.
struct StagePositionUm {
  double x_um = 0, y_um = 0, z_um = 0;
};

/// Everything needed to interpret a frame. Times are ns on the image server's acquisition clock.
struct FrameHeader {
  std::uint64_t sequence = 0;
  std::int64_t scan_start_ns = 0;
  std::int64_t scan_end_ns = 0;
  int width = 0;
  int height = 0;
  int bit_depth = 8;  ///< 8 or 16
  double pixel_size_nm = 0;
  double dwell_ns = 0;
  double magnification = 0;
  double wd_mm = 0;
  int focus_step = 0;
  double scan_rotation_deg = 0;
  StagePositionUm stage;
  std::uint64_t settings_generation = 0;  ///< parameter generation in force at scan start
  int line_repeat = 1;
  int frame_repeat = 1;
  double beam_kv = 0;
  double probe_current_pa = 0;
  double brightness = 0;   ///< detector offset, %
  double contrast = 0;     ///< detector gain, %
  double stigmator_x = 0;  ///< %
  double stigmator_y = 0;  ///< %
  double aperture_um = 0;
  int raster_width = 0;        ///< the width setting: the full raster the scan area lies in (px)
  int raster_height = 0;       ///< the height setting (px)
  int scan_x = 0, scan_y = 0;  ///< reduced scan area offset in raster px
  int scan_w = 0, scan_h = 0;  ///< reduced scan area size in raster px (0: to the raster edge)
  int scan_step = 1;           ///< raster positions per frame pixel
  double beam_shift_x_um = 0, beam_shift_y_um = 0;
};

/// One image with its header. `image` is CV_8UC1 or CV_16UC1 matching header.bit_depth.
struct Frame {
  FrameHeader header;
  cv::Mat image;
};

using FramePtr = std::shared_ptr<const Frame>;

}  // namespace semservo::core
