#pragma once
/// Depth from focus helpers (thesis section 4.2): regions of interest for per-object autofocus,
/// depth of focus (eq. 4.1-4.2) and the inter-object depth of eq. 4.24 with its uncertainty.
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

/// One object region: its bounding box (usable as a sharpness ROI) and its pixel mask.
struct RegionOfInterest {
  int label = 0;
  cv::Rect box;
  cv::Mat mask;  ///< CV_8UC1 over the whole image, 255 inside the region
  int area_px = 0;
  double mean_intensity = 0;
};

/// Connected regions brighter (or, with `dark`, darker) than `threshold` grey levels (< 0:
/// Otsu's threshold), after a small opening; regions under `min_area_px` are dropped. Sorted by
/// decreasing area. Throws std::invalid_argument for an empty or multi-channel image.
std::vector<RegionOfInterest> rois_from_threshold(const cv::Mat& image, double threshold = -1,
                                                  bool dark = false, int min_area_px = 200);

/// Watershed segmentation (markers from Otsu foreground, its distance transform and the sure
/// background): CV_32SC1 labels, 1..n for regions, 0 for the background, -1 on boundaries.
cv::Mat watershed_labels(const cv::Mat& image, double foreground_fraction = 0.4);

/// Regions of a label image (labels > 0), as for rois_from_threshold.
std::vector<RegionOfInterest> rois_from_labels(const cv::Mat& labels, const cv::Mat& image,
                                               int min_area_px = 200);

/// A large axis-aligned rectangle inside a mask (grown from the point farthest from the mask's
/// border), so that a sharpness ROI sees one object only. Empty when the mask is empty.
cv::Rect inscribed_box(const cv::Mat& mask);

/// The inscribed box of `mask` grown by `margin_px` on every side, clipped to the mask's frame:
/// it reaches over the region's outline. A plain object (a gripper's flat jaw) is focused by
/// its outline, which sharpens at its height; its inscribed box holds little but noise.
/// `margin_px` < 0: default_outline_margin_px(mask.cols). Empty when the mask is empty.
cv::Rect outline_box(const cv::Mat& mask, int margin_px = -1);
/// Frame width / 128, at least 2 px (4 px at 512, 2 at 256: on the simulated gripper at 300x
/// the Z_io error over six seeds fell from 217 to 57 um at 512 x 512, 238 to 41 um at 256).
int default_outline_margin_px(int frame_width);

/// Beam semi-angle alpha = A / (2 Z) (eq. 4.1), in rad.
double beam_semi_angle_rad(double aperture_um, double wd_mm);

/// Depth of focus D = delta / alpha = 2 delta Z / A (eq. 4.2) in um, with delta the resolution
/// on the sample (the pixel size).
double depth_of_focus_um(double pixel_size_um, double aperture_um, double wd_mm);

/// Aperture for a shape-from-focus stack `step_um` apart (eq. 4.2 solved for A): the smallest
/// of `apertures_um` whose depth of focus at `wd_mm` is at most `max_dof_per_step` steps, or
/// the largest when none is. On the simulated gripper scene (300 um steps, 512 x 512, 360 ns)
/// a depth of focus of 0.4 step (100 um aperture) gave 0.76-0.83 step RMS, 0.8 step (50 um)
/// 1.29-1.42: a stack whose images overlap in focus loses the per-pixel peak.
/// Throws std::invalid_argument for an empty list or a non-positive step or pixel size.
double aperture_for_depth_step_um(double pixel_size_um, double wd_mm, double step_um,
                                  const std::vector<double>& apertures_um,
                                  double max_dof_per_step = 0.4);

/// Inter-object depth of eq. 4.24 and its uncertainty.
struct InterObjectDepth {
  double z_io_um = 0;         ///< |Z_part - Z_gripper|
  double uncertainty_um = 0;  ///< half depth of focus of each object, added in quadrature
};

InterObjectDepth inter_object_depth(double wd_part_mm, double wd_gripper_mm, double dof_part_um,
                                    double dof_gripper_um);

}  // namespace semservo::vision
