#pragma once
/// Internal to semservo::sim: the noise-free signal of each scan line, read from a probe-blurred
/// raster of the specimen (and the gripper) rendered for a segment of lines at a time.
#include <opencv2/core.hpp>
#include <vector>

#include "render_job.hpp"
#include "semservo/sim/specimen.hpp"

namespace semservo::sim {

/// Probe blur of one surface layer: Gaussian sigmas (raster px) along the astigmatism axes at
/// angle psi, and the defocus darkening.
struct LayerBlur {
  double sa = 0, sb = 0, psi = 0, dark = 1;
};

/// Renders frame lines from raster segments: a blurred raster valid for the lines near its
/// reference displacement, re-rendered when a line leaves it or the scene moves by more than the
/// segment's margin. Scan step q: the beam, with the same probe, visits every q-th raster
/// position, so each sample is one probe footprint at the centre of its q x q cell
/// (undersampling, not an average over the cell); the specimen is rendered and blurred on the
/// raster grid (pixel pr) and read at the cells' centres.
/// Owns its scratch rasters, reused from frame to frame: one instance per rendering thread.
class RasterSegments {
 public:
  /// Sets up a frame of `job`, which must outlive the frame: scan geometry, probe blur per
  /// layer and the coarseness of the render grid.
  void begin_frame(const RenderJob& job);
  /// Image motion (raster px, scan axes) of a chamber displacement (um).
  void to_px(double dx_um, double dy_um, double& ix, double& iy) const {
    ix = (dx_um * ct_ + dy_um * st_) / pr_;
    iy = (-dx_um * st_ + dy_um * ct_) / pr_;
  }
  /// Margin for motion within one segment. On the virtual clock every line's displacement is
  /// known up front (`all_lines`, relative to the first), so a still scene needs none; in real
  /// time (nullptr) allow 8 raster px, then re-raster.
  void set_motion_margin(const std::vector<LineState>* all_lines);
  /// Noise-free signal of frame line j scanned at line state L: clean[0, frame width).
  void render_line(const LineState& L, int j, float* clean);
  /// Noise-free signal at render point (x, y) (raster px from frame pixel (0, 0)'s centre, any
  /// real position within the frame plus a pixel) scanned at line state L: an external scan's
  /// beam between the grid points. Re-rasters when y leaves the segment or the scene moved.
  float sample_point(const LineState& L, double x, double y);

 private:
  void build_segment(int ja, int jb, const LineState& r);
  /// Renders the carried parts (job.carried) into carried_, each occluded by the fingers and
  /// blurred at its height, and adds their coverage to cover_ (the gripper's, on entry), on the
  /// gripper-frame grid gg.
  void add_carried(const RasterGrid& gg);
  void sample_row(const cv::Mat& S, double dxp, double dyp, int j, float* out, bool add) const;
  /// Displacement (raster px) of L from the segment's reference (specimen sd, gripper gd);
  /// false when it leaves the segment's motion margin.
  bool displacement_fits(const LineState& L, double& sdx, double& sdy, double& gdx,
                         double& gdy) const;
  /// Bilinear read of raster S at render point (x, y) of the current segment.
  float read_point(const cv::Mat& S, double x, double y) const;

  const RenderJob* job_ = nullptr;
  int W_ = 0, H_ = 0, q_ = 1, k_ = 1, m_ = 0;
  double th_ = 0, ct_ = 1, st_ = 0, c0_ = 0, pr_ = 1;
  double exx_ = 0, exy_ = 0, eyx_ = 0, eyy_ = 0, ox_ = 0, oy_ = 0;
  double smax_ = 0, motion_px_ = 8;
  std::vector<LayerBlur> lb_;
  LayerBlur gb_;
  std::vector<LayerBlur> cb_;  ///< one per carried part (job.carried), at its height
  // The current segment: lines [seg_j0_, seg_j1_) rendered at displacement ref_.
  LineState ref_{};
  int seg_j0_ = 0, seg_j1_ = -1;
  // Scratch reused across segments and frames.
  cv::Mat spec_, grip_, grip_cover_, grip_yield_, part_cover_, part_yield_, cover_, carried_;
  std::vector<cv::Mat> layers_;
  RasterScratch raster_scratch_;
};

}  // namespace semservo::sim
