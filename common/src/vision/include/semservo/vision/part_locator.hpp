#pragma once
/// Locating the objects of a micro-handling scene in an SEM frame (issue L): a part (by a taught
/// template or by segmentation) and the gripper's finger tips, in pixels with sub-pixel
/// precision. Pure: no I/O, no devices.
#include <optional>
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

/// A part's pose in the image.
struct PartPose {
  cv::Point2d centre_px;  ///< sub-pixel
  double angle_deg = 0;   ///< in-plane rotation, image axes, in (-45, 45] for a square part
  cv::Size2d size_px;
  double score = 0;  ///< match quality in [0, 1] (normalised correlation or solidity)
  cv::Rect box;      ///< bounding box, clipped to the image
};

/// Parts found by segmentation: compact regions of about `expected_side_px` side that stand
/// out from the substrate (bright or dark), sorted by score. `exclude` (CV_8U, optional) masks
/// pixels that are not candidates (the gripper's fingers). Throws std::invalid_argument for
/// an empty or multi-channel image or a non-positive size.
std::vector<PartPose> find_parts(const cv::Mat& image, double expected_side_px,
                                 const cv::Mat& exclude = {});

/// A taught part: the template cut from a frame around a located part.
struct PartTemplate {
  cv::Mat image;         ///< CV_32F, zero mean
  double angle_deg = 0;  ///< the part's angle in the template
  /// The part's size (teach_part copies the pose's): match_part reports it and low-passes the
  /// frame to the part's scale as teach_part did the template. Empty: half the template side.
  cv::Size2d size_px;
};
PartTemplate teach_part(const cv::Mat& image, const PartPose& pose, int margin_px = 4);

/// Best match of `templ` in `image` within `search` (whole image when empty), rotations within
/// +-max_angle_deg; nullopt when the best normalised correlation is under `min_score`.
std::optional<PartPose> match_part(const cv::Mat& image, const PartTemplate& templ,
                                   cv::Rect search = {}, double max_angle_deg = 15,
                                   double min_score = 0.5);

/// The gripper's two fingers entering the field, and their tips.
struct FingerTips {
  cv::Point2d left_tip_px, right_tip_px;  ///< inner corners of the tips
  cv::Point2d centre_px;                  ///< between the tips: where a part is gripped
  double gap_px = 0;                      ///< inner edge to inner edge
  double axis_angle_deg = 0;              ///< direction the fingers point, image axes
  cv::Rect left_box, right_box;           ///< finger regions, usable as sharpness ROIs
  /// The fingers' pixels (255; CV_8U, frame size), grown over their blurred edges: pass it as
  /// find_parts' `exclude`, so that finger corners and parts half under a finger are not parts.
  cv::Mat mask;
};
/// nullopt (never a guess) when two fingers are not both in view.
std::optional<FingerTips> find_finger_tips(const cv::Mat& image);

}  // namespace semservo::vision
