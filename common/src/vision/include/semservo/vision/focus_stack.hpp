#pragma once
/// Focus stacks (thesis sections 4.2-4.3): scoring a stack, local normalised variance
/// (eq. 4.25), shape from focus (algorithm 2) with sub-step interpolation, outlier rejection
/// and a smooth regularised surface fit in the spirit of D'Errico's gridfit. Pure functions on
/// cv::Mat; no I/O.
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/vision/sharpness.hpp"

namespace semservo::vision {

/// How the peak of three samples around a maximum is interpolated.
enum class PeakInterpolation {
  none,      ///< integer index of the maximum
  parabola,  ///< vertex of the parabola through the three samples
  gaussian,  ///< vertex of the parabola through their logarithms (exact for a Gaussian peak)
};

/// Offset in [-0.5, 0.5] of the peak from the middle sample, for equally spaced samples
/// (s_minus, s_0, s_plus) with s_0 the largest. Falls back from Gaussian to parabola when a
/// sample is not positive; returns 0 when the three are equal.
double interpolate_peak_offset(double s_minus, double s_0, double s_plus,
                               PeakInterpolation method = PeakInterpolation::gaussian);

/// Sharpness of every image of a stack.
struct FocusStackScores {
  std::vector<double> scores;           ///< one per image, in the order given
  int best_index = -1;                  ///< 0-based index of the largest score
  double best_index_interpolated = -1;  ///< sub-step peak position (index units)
};

/// Scores each image (CV_8UC1 or CV_16UC1, all the same size) with `f` inside `roi` (empty =
/// whole image). Throws std::invalid_argument for an empty stack or images that differ in size
/// or bit depth (a score scales with the grey-level range: 16-bit scores 257x an 8-bit copy).
FocusStackScores score_focus_stack(const std::vector<cv::Mat>& images,
                                   SharpnessFunction f = SharpnessFunction::normalized_variance,
                                   cv::Rect roi = {},
                                   PeakInterpolation interpolation = PeakInterpolation::gaussian);

/// Local normalised variance of eq. 4.25 in an n x n neighbourhood (n odd >= 3): CV_32FC1 map
/// of var/mean over the window (0 where the local mean is 0). Borders are reflected.
cv::Mat local_normalized_variance(const cv::Mat& image, int n = 5);

struct ShapeFromFocusOptions {
  /// n of eq. 4.25 (thesis: 5). 3 keeps the sharp edge of a nearer object from reaching as far
  /// into its neighbours; the aggregation below supplies the averaging.
  int window = 3;
  /// Side (px, odd) of a box that averages the focus measure before the per-pixel maximum
  /// (1 = off, 0 = auto: 15). Averaged, a pixel's index rests on the texture of its
  /// neighbourhood, not on the noise of a few pixels (on the simulated SEM at 300x the 3x3
  /// measure's best frame is only ~1.3x its stack mean at 512 x 512, 360 ns; even at 256 x 256,
  /// 10 us, per pixel the plain stage peaks 1-6 steps off).
  int aggregate_window = 0;
  /// At a height step the sharp edge of the nearer object wins every window that reaches over
  /// it, so the nearer object grows. A grey erosion of the height (px; 0 = off, < 0 = auto)
  /// takes it back. Auto: 0 when edge_snap_px is on (it puts the edge back instead); else
  /// with the guided aggregation below, half the guide window (the guide
  /// of a pixel that close to the edge already mixes both sides; on the simulated gripper scene
  /// the remaining bleed is 2 px); with a plain box, a fifth of the aggregation window.
  int edge_erosion_px = -1;
  /// Near a height step every focus window reaches over both surfaces, so the sharper side wins
  /// a band around the edge (the nearer object grows, or a narrow one shrinks). Pixels within
  /// (r - 1) / 2 px of a jump of more than 3 steps in the index map take the weighted median
  /// index of the pixels off such bands within r px, each weighing by how alike the two pixels'
  /// brightness (3 x 3 mean) through the stack is: the brightness locates the step to a pixel
  /// where the focus measure cannot. r px; 0 = off, < 0 = auto: 12 with aggregation, else off.
  /// With it on, the erosion's auto is 0.
  int edge_snap_px = -1;
  /// Edge-aware aggregation: each neighbour q of p counts with the weight
  /// exp(-|m(q) - m(p)|^2 / (2 s^2)), m the vector of the pixel's local means (guide_window)
  /// through the stack and s^2 the stack's typical (median) such distance between
  /// independent neighbourhoods. A surface at another height changes its brightness differently
  /// through the stack (it is sharp and bright where the other is blurred and dim), so the
  /// average stays on one surface and a near object's sharp edge does not spread into its
  /// neighbours (the "bleeding" a plain box average and the erosion above only shrink).
  bool guided_aggregation = true;
  int guide_window = 5;  ///< side (px, odd) of the local mean forming the guide
  /// Multiplies s^2 (larger: closer to a plain box average). 8: wide enough that the texture
  /// of one surface (particles on the stage) still pools with its plain parts, narrow enough
  /// to stop at a surface 10 steps away (simulated gripper scene at 300x, 0 dB).
  double guide_scale = 8.0;
  /// Edge-preserving surface fit: Cauchy scale of the fit's second differences, in WD steps of
  /// the stack (0 = plain least squares; see fit_smooth_surface).
  double edge_scale_steps = 1.0;
  PeakInterpolation interpolation = PeakInterpolation::gaussian;
  /// A pixel is kept only when its best focus measure exceeds the mean over the stack by this
  /// factor (textureless pixels carry no depth).
  double min_peak_ratio = 1.3;
  int median_kernel = 5;              ///< median filter of the index map (0 = off)
  double max_median_deviation = 1.5;  ///< reject pixels this many steps from the median map
  /// Optional CV_32SC1 region labels (e.g. a watershed): per region, reject pixels whose index
  /// is more than `mode_tolerance_steps` from the region's most frequent index (thesis 4.3.2).
  /// Empty with a tolerance >= 0: the regions of region_labels_from_threshold() on the
  /// all-in-focus image (the thesis' regions are the segmented objects and the plane).
  cv::Mat region_labels;
  double mode_tolerance_steps = -1;  ///< < 0: no per-region mode threshold
  /// The threshold assumes one height per region: a region whose mode (+-1 index) holds less
  /// than this share of its valid pixels (two heights under one brightness) is left alone.
  double mode_min_share = 0.5;
  double smoothness = 2.0;  ///< regularisation weight of the surface fit
  int node_spacing_px = 4;  ///< grid node spacing of the surface fit (gridfit tilesize)
  bool fit_surface = true;
};

struct ShapeFromFocusResult {
  cv::Mat index_map;      ///< CV_32FC1 sub-step best index per pixel
  cv::Mat valid;          ///< CV_8UC1, 255 where the index passed the outlier rejection
  cv::Mat raw_height_um;  ///< CV_32FC1 height from index_map (NaN where not valid)
  cv::Mat height_um;      ///< CV_32FC1 smooth surface over every pixel (or raw if no fit)
  cv::Mat all_in_focus;   ///< CV_8UC1 composite of the sharpest pixels (texture for a mesh)
  double valid_fraction = 0;
  int aggregate_window = 1;  ///< the aggregation used (resolved when the option was auto)
};

/// Shape from focus (algorithm 2). `wd_um[k]` is the working distance of image k; heights are
/// measured upwards from the plane focused at the largest WD: h = max(wd_um) - wd(index).
/// Throws std::invalid_argument for fewer than 3 images, mismatched sizes or wd count.
ShapeFromFocusResult shape_from_focus(const std::vector<cv::Mat>& stack,
                                      const std::vector<double>& wd_um,
                                      const ShapeFromFocusOptions& options = {});

/// Labels (CV_32SC1, 0 = none) of the Otsu regions of both polarities of `image` (CV_8UC1 or
/// CV_16UC1) of at least `min_area_px` pixels: one label per connected region.
cv::Mat region_labels_from_threshold(const cv::Mat& image, int min_area_px);

/// Smooth surface z(x, y) over the whole image from the samples in `values` (CV_32FC1) where
/// `mask` is non-zero: bilinear grid with nodes every `node_spacing_px`, least squares on the
/// data plus `smoothness` times the squared second differences (gridfit's "gradient"
/// regulariser), solved with a sparse Cholesky factorisation. With `edge_scale` > 0 (height
/// units) the penalty is robust (iteratively reweighted, Cauchy with that scale): steps much
/// higher than edge_scale stay steps instead of being smoothed over. Throws when no sample is
/// valid.
cv::Mat fit_smooth_surface(const cv::Mat& values, const cv::Mat& mask, double smoothness = 0.5,
                           int node_spacing_px = 4, double edge_scale = 0);

}  // namespace semservo::vision
