#pragma once
/// Locating the objects of a micro-handling scene in an SEM frame (issue L): a part (by a taught
/// template or by segmentation) and the gripper's finger tips, in pixels with sub-pixel
/// precision. Pure: no I/O, no devices. Images: single-channel, any depth (8, 16 bit, float).
/// Image axes: x right, y down, pixel centres at integer coordinates; an angle turns x towards
/// y (clockwise on screen). Errors against the simulator's truth: tests/unit/vision.
#include <optional>
#include <vector>

#include <opencv2/core.hpp>

namespace semservo::vision {

/// A part's pose in the image.
struct PartPose {
  cv::Point2d centre_px;  ///< sub-pixel
  double angle_deg = 0;   ///< in-plane rotation, image axes, in (-45, 45] for a square part
  cv::Size2d size_px;     ///< along the part's axes (rims and blur included)
  /// Match quality in [0, 1]: normalised correlation with a model square (find_parts) or with
  /// the template, times a contrast factor (match_part, see there).
  double score = 0;
  cv::Rect box;  ///< bounding box, clipped to the image
};

/// Parts found by segmentation: compact regions of about `expected_side_px` side that stand
/// out from the substrate (bright or dark), sorted by score. `exclude` (CV_8U, optional) masks
/// pixels that are not candidates (the gripper's fingers: pass FingerTips::mask, else a blurred
/// finger's corners can pass for parts). A part whose outline is not square (cut by a finger)
/// or lies within 0.6 side + 4 px of the frame's edge is left out. Centre and angle come from the
/// part's own symmetries (turns and mirrors of a square), so rims, blur and contrast do not
/// pull them; the angle of a small part at 0 dB is the weak figure (about 1.3 deg RMS at 14 px
/// in one frame). Throws std::invalid_argument for an empty or multi-channel image, a
/// non-positive size or an exclude mask of another size or type.
std::vector<PartPose> find_parts(const cv::Mat& image, double expected_side_px,
                                 const cv::Mat& exclude = {});

/// A taught part: the template cut from a frame around a located part.
struct PartTemplate {
  cv::Mat image;         ///< CV_32F, zero mean, low-passed to the part's scale
  double angle_deg = 0;  ///< the part's angle in the template
  /// The part's size (teach_part copies the pose's): match_part reports it and low-passes the
  /// frame to the part's scale as teach_part did the template. Empty: half the template side.
  cv::Size2d size_px;
};
/// Cuts the template (odd square side: the part at any turn plus `margin_px`) centred on the
/// pose's sub-pixel centre. Throws std::invalid_argument for a pose without size or outside.
PartTemplate teach_part(const cv::Mat& image, const PartPose& pose, int margin_px = 4);

/// Best match of `templ` in `image` within `search` (the region the template slides in; whole
/// image when empty, grown to hold the template when smaller), rotations within
/// +-max_angle_deg of the template's; then the sub-pixel centre and the angle by the part's
/// symmetries, as find_parts. The score is the normalised correlation times min(1, gain / 0.5),
/// gain the match's contrast over the template's: a faint blob of substrate texture can
/// correlate at 0.8 with a part's shape, and a contrast drift up to 2x is not penalised.
/// nullopt when that score is under `min_score`.
std::optional<PartPose> match_part(const cv::Mat& image, const PartTemplate& templ,
                                   cv::Rect search = {}, double max_angle_deg = 15,
                                   double min_score = 0.5);

/// The gripper's two fingers entering the field, and their tips.
struct FingerTips {
  /// Inner corners of the tips; left is on the left looking along the axis on screen.
  cv::Point2d left_tip_px, right_tip_px;
  cv::Point2d centre_px;      ///< between the tips: where a part is gripped
  double gap_px = 0;          ///< inner edge to inner edge, at the tips
  double axis_angle_deg = 0;  ///< direction the fingers point (base to tip), image axes
  /// The tip portion of each finger, inset (about 1.2 x 0.7 finger widths): sharpness ROIs.
  cv::Rect left_box, right_box;
  /// The fingers' pixels (255; CV_8U, frame size), grown by a few px: pass it as find_parts'
  /// `exclude`, so that finger corners and parts half under a finger are not parts.
  cv::Mat mask;
};
/// The two fingers entering the field from one side, their inner edges (long, straight:
/// they give the axis) and tip ends. nullopt (never a guess) when two fingers are not both in
/// view with their tips: one finger, none, tips beyond the frame, pure noise, and a closed
/// gripper whose fingers merge into one region in the image (a gap under about 12 px; fingers
/// holding a part, which joins them at the tips only, are found). An edge-effect rim (brighter
/// just inside a finger's edge) makes each edge read a little outside the finger: on the
/// simulator the gap reads about 1.5 px short, the centre does not move. Throws
/// std::invalid_argument for an empty or multi-channel image.
std::optional<FingerTips> find_finger_tips(const cv::Mat& image);

}  // namespace semservo::vision
