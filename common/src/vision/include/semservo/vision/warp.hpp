#pragma once
/// Drift correction by inverse mapping (thesis eq. 3.21) and the thesis' evaluation metrics:
/// MSE on the valid ROI (eq. 3.25) and the disparity map (figure 3.25). Pure, no I/O.
#include <opencv2/core.hpp>

namespace semservo::vision {

/// A corrected image on the reference grid and where it is defined.
struct CorrectedImage {
  cv::Mat image;        ///< same type and size as the current image; 0 where undefined
  cv::Mat valid_mask;   ///< CV_8U, 255 where p2 = H p lies inside the current image (exact for a
                        ///< translation, conservative by half a pixel otherwise)
  cv::Rect valid_rect;  ///< largest axis-aligned rectangle found inside the valid region
};

/// Corrected(p) = current(H p) for every reference pixel p (eq. 3.21: inverse mapping, so every
/// corrected pixel is sampled, none is left unassigned). H maps reference px -> current px, as
/// returned by registration. interpolation: cv::INTER_LINEAR (default) or cv::INTER_CUBIC.
/// Throws std::invalid_argument on an empty image or a singular H.
CorrectedImage correct_drift(const cv::Mat& current, const cv::Matx33d& H,
                             int interpolation = 1 /* cv::INTER_LINEAR */);

/// The thesis' evaluation ROI: centred in the valid rectangle, covering area_fraction of it
/// (each side scaled by sqrt(area_fraction)).
cv::Rect evaluation_roi(const CorrectedImage& corrected, double area_fraction = 0.9);

/// Mean squared error between reference and corrected over roi, in squared grey levels of the
/// input (eq. 3.25). Throws std::invalid_argument on size mismatch or an empty ROI.
double mse_on_roi(const cv::Mat& reference, const cv::Mat& corrected, cv::Rect roi);

/// Local displacement between reference and corrected images: phase correlation in blocks.
struct DisparityMap {
  cv::Mat dx_px;      ///< CV_32F, one value per block (NaN where the block was refused)
  cv::Mat dy_px;      ///< CV_32F
  cv::Rect roi;       ///< analysed region
  int block_px = 0;   ///< block side
  int step_px = 0;    ///< distance between block origins
  double rms_px = 0;  ///< RMS of |(dx, dy)| over accepted blocks
  int refused = 0;    ///< blocks without a significant peak (flat areas)
};

/// Disparity map over roi with square blocks of block_px, every step_px.
DisparityMap disparity_map(const cv::Mat& reference, const cv::Mat& corrected, cv::Rect roi,
                           int block_px = 64, int step_px = 32);

/// A false-colour picture of a disparity map (|d| as brightness, direction as hue), upscaled to
/// the ROI size, for reports. scale_px = displacement drawn at full brightness.
cv::Mat render_disparity(const DisparityMap& map, double scale_px = 1.0);

}  // namespace semservo::vision
