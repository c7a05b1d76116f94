#pragma once
/// Line-offset/gain correction (destriping): a corrected view of a frame for display and
/// analysis. It changes pixel values, so it is never applied to frames used for measurement
/// (quality, drift, focus, servo take the raw frame); callers ask for it explicitly and keep it
/// apart from the raw frame.
///
/// Model: each scan line y carries its own gain g_y and offset o_y, raw(y, x) = g_y * clean(y, x)
/// + o_y + pixel noise. The reference for row y is the median, column by column, of the current
/// corrected rows y-k..y+k: smooth across rows and following the specimen (a median keeps step
/// and ramp edges of the specimen where a mean across rows would smear them). Each row of the
/// raw image (box-smoothed along x, which keeps a per-row gain and offset) is fitted to its
/// reference by a robust line fit (Huber, then Tukey's biweight: pixels where the reference
/// misses the specimen, such as features shorter than k rows, weigh little; so do pixels whose
/// median window straddles an edge along the line, and a row that loses most of its weight that
/// way stays as it is). The corrected rows give the next reference; a few rounds converge. What
/// is smooth across rows is taken out of the estimates each round (the reference follows it).
///
/// What it cannot see: a brightness change that is smooth across rows, and a specimen structure
/// that runs along most of a line (indistinguishable from a stripe). Gains average about 1 and
/// the corrected image keeps the input's mean. Measured figures: docs/results/quality.md,
/// "Destriping (corrected view)".
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

struct DestripeOptions {
  int reference_rows = 3;       ///< k: the reference of row y is the median of rows y-k..y+k
  int iterations = 3;           ///< rounds of reference -> fit -> correct (more drift: see docs)
  bool fit_gain = true;         ///< false: offsets only (gains stay 1)
  double gain_prior_sd = 0.02;  ///< ridge towards gain 1 (sd of the prior): a row's gain is
                                ///< seen only through its contrast, so weakly
  int smooth_px = 15;           ///< box width along x applied before the fit (odd, 1 = none)
};

/// The corrected image and what was removed: raw(y, x) = gain[y] * image(y, x) + offset[y]
/// (before rounding and clipping to the input type's range).
struct DestripeResult {
  cv::Mat image;               ///< same size and type as the input
  std::vector<double> offset;  ///< per row, grey levels of the input
  std::vector<double> gain;    ///< per row, about 1 on average
  double stripe_std = 0;       ///< std over rows of the row means of (raw - corrected)
  int rows_corrected = 0;      ///< rows whose mean |raw - corrected| is >= 0.5 grey levels
  double max_abs_change = 0;   ///< largest |raw - corrected| of any pixel (grey levels)
};

/// Destripes a single-channel CV_8U, CV_16U or CV_32F image (integer results rounded and
/// clipped to the type's range). Throws std::invalid_argument for an empty image, another type,
/// non-finite float pixels, fewer than 3 rows or 8 columns, or options out of range (naming
/// the option).
DestripeResult destripe(const cv::Mat& image, const DestripeOptions& options = {});

}  // namespace semservo::vision
