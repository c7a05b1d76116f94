#include "semservo/vision/depth_from_focus.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

#include <opencv2/imgproc.hpp>

namespace semservo::vision {

namespace {

cv::Mat to_8bit(const cv::Mat& image, const char* what) {
  if (image.empty()) throw std::invalid_argument(std::string(what) + ": empty image");
  if (image.channels() != 1)
    throw std::invalid_argument(std::string(what) + ": image must be single-channel");
  if (image.type() == CV_8UC1) return image;
  cv::Mat out;
  cv::normalize(image, out, 0, 255, cv::NORM_MINMAX, CV_8U);
  return out;
}

}  // namespace

std::vector<RegionOfInterest> rois_from_labels(const cv::Mat& labels, const cv::Mat& image,
                                               int min_area_px) {
  if (labels.type() != CV_32SC1 || labels.size() != image.size())
    throw std::invalid_argument("rois_from_labels: labels must be CV_32SC1 of the image size");
  double max_label = 0;
  cv::minMaxLoc(labels, nullptr, &max_label);
  std::vector<RegionOfInterest> out;
  for (int l = 1; l <= static_cast<int>(max_label); ++l) {
    RegionOfInterest roi;
    roi.label = l;
    roi.mask = labels == l;
    roi.area_px = cv::countNonZero(roi.mask);
    if (roi.area_px < min_area_px) continue;
    roi.box = cv::boundingRect(roi.mask);
    roi.mean_intensity = cv::mean(image, roi.mask)[0];
    out.push_back(std::move(roi));
  }
  std::sort(out.begin(), out.end(), [](const RegionOfInterest& a, const RegionOfInterest& b) {
    return a.area_px > b.area_px;
  });
  return out;
}

std::vector<RegionOfInterest> rois_from_threshold(const cv::Mat& image, double threshold, bool dark,
                                                  int min_area_px) {
  const cv::Mat im8 = to_8bit(image, "rois_from_threshold");
  cv::Mat bin;
  const int type =
      (dark ? cv::THRESH_BINARY_INV : cv::THRESH_BINARY) | (threshold < 0 ? cv::THRESH_OTSU : 0);
  cv::Mat smooth;
  cv::GaussianBlur(im8, smooth, cv::Size(5, 5), 1.5);
  cv::threshold(smooth, bin, std::max(threshold, 0.0), 255, type);
  cv::morphologyEx(bin, bin, cv::MORPH_OPEN, cv::getStructuringElement(cv::MORPH_ELLIPSE, {5, 5}));
  cv::Mat labels;
  cv::connectedComponents(bin, labels, 8, CV_32S);
  return rois_from_labels(labels, image, min_area_px);
}

cv::Mat watershed_labels(const cv::Mat& image, double foreground_fraction) {
  const cv::Mat im8 = to_8bit(image, "watershed_labels");
  if (!(foreground_fraction > 0 && foreground_fraction < 1))
    throw std::invalid_argument("watershed_labels: foreground fraction must be in (0, 1)");
  cv::Mat smooth, bin;
  cv::GaussianBlur(im8, smooth, cv::Size(5, 5), 1.5);
  cv::threshold(smooth, bin, 0, 255, cv::THRESH_BINARY | cv::THRESH_OTSU);
  const cv::Mat kernel = cv::getStructuringElement(cv::MORPH_ELLIPSE, {5, 5});
  cv::morphologyEx(bin, bin, cv::MORPH_OPEN, kernel, {-1, -1}, 2);
  cv::Mat sure_bg, dist, sure_fg, unknown;
  cv::dilate(bin, sure_bg, kernel, {-1, -1}, 3);
  cv::distanceTransform(bin, dist, cv::DIST_L2, 5);
  double max_dist = 0;
  cv::minMaxLoc(dist, nullptr, &max_dist);
  cv::threshold(dist, sure_fg, foreground_fraction * max_dist, 255, cv::THRESH_BINARY);
  sure_fg.convertTo(sure_fg, CV_8U);
  cv::subtract(sure_bg, sure_fg, unknown);
  cv::Mat markers;
  cv::connectedComponents(sure_fg, markers, 8, CV_32S);
  markers += 1;               // background marker 1, objects 2..n+1
  markers.setTo(0, unknown);  // to be flooded
  cv::Mat colour;
  cv::cvtColor(im8, colour, cv::COLOR_GRAY2BGR);
  cv::watershed(colour, markers);
  // Shift so that objects are 1..n, background 0, boundaries stay -1.
  for (int r = 0; r < markers.rows; ++r) {
    int* m = markers.ptr<int>(r);
    for (int c = 0; c < markers.cols; ++c) m[c] = m[c] > 0 ? m[c] - 1 : m[c];
  }
  return markers;
}

cv::Rect inscribed_box(const cv::Mat& mask) {
  if (mask.empty() || mask.type() != CV_8UC1)
    throw std::invalid_argument("inscribed_box: mask must be a non-empty CV_8UC1 image");
  cv::Mat padded;
  cv::copyMakeBorder(mask, padded, 1, 1, 1, 1, cv::BORDER_CONSTANT, 0);
  cv::Mat dist;
  cv::distanceTransform(padded, dist, cv::DIST_L2, 5);
  double max_d = 0;
  cv::Point at;
  cv::minMaxLoc(dist, nullptr, &max_d, nullptr, &at);
  if (max_d < 1) return {};
  at -= cv::Point(1, 1);
  const int half = std::max(0, static_cast<int>(max_d / std::sqrt(2.0)) - 1);
  cv::Rect r(at.x - half, at.y - half, 2 * half + 1, 2 * half + 1);
  r &= cv::Rect(0, 0, mask.cols, mask.rows);
  auto strip_inside = [&](const cv::Rect& q) {  // the one-pixel strip to be added
    return q.x >= 0 && q.y >= 0 && q.x + q.width <= mask.cols && q.y + q.height <= mask.rows &&
           cv::countNonZero(mask(q)) == q.area();
  };
  // Grow one pixel at a time in any direction that stays inside the mask.
  for (bool grew = true; grew;) {
    grew = false;
    if (strip_inside({r.x, r.y - 1, r.width, 1}))
      r = {r.x, r.y - 1, r.width, r.height + 1}, grew = true;
    if (strip_inside({r.x, r.y + r.height, r.width, 1})) r.height += 1, grew = true;
    if (strip_inside({r.x - 1, r.y, 1, r.height}))
      r = {r.x - 1, r.y, r.width + 1, r.height}, grew = true;
    if (strip_inside({r.x + r.width, r.y, 1, r.height})) r.width += 1, grew = true;
  }
  return r;
}

double beam_semi_angle_rad(double aperture_um, double wd_mm) {
  if (!(aperture_um > 0) || !(wd_mm > 0))
    throw std::invalid_argument("beam_semi_angle_rad: aperture and WD must be positive");
  return std::atan(aperture_um / (2.0 * wd_mm * 1000.0));  // eq. 4.1
}

cv::Rect outline_box(const cv::Mat& mask, int margin_px) {
  const cv::Rect b = inscribed_box(mask);
  if (b.empty()) return b;
  const int m = margin_px < 0 ? default_outline_margin_px(mask.cols) : margin_px;
  return cv::Rect(b.x - m, b.y - m, b.width + 2 * m, b.height + 2 * m) &
         cv::Rect(0, 0, mask.cols, mask.rows);
}

int default_outline_margin_px(int frame_width) { return std::max(2, frame_width / 128); }

double depth_of_focus_um(double pixel_size_um, double aperture_um, double wd_mm) {
  if (!(pixel_size_um > 0))
    throw std::invalid_argument("depth_of_focus_um: pixel size must be positive");
  return pixel_size_um / std::tan(beam_semi_angle_rad(aperture_um, wd_mm));  // eq. 4.2
}

double aperture_for_depth_step_um(double pixel_size_um, double wd_mm, double step_um,
                                  const std::vector<double>& apertures_um,
                                  double max_dof_per_step) {
  if (apertures_um.empty())
    throw std::invalid_argument("aperture_for_depth_step_um: no aperture to choose from");
  if (!(step_um > 0) || !(max_dof_per_step > 0))
    throw std::invalid_argument("aperture_for_depth_step_um: the depth step must be positive");
  std::vector<double> a = apertures_um;
  std::sort(a.begin(), a.end());
  for (double ap : a)
    if (depth_of_focus_um(pixel_size_um, ap, wd_mm) <= max_dof_per_step * step_um) return ap;
  return a.back();
}

InterObjectDepth inter_object_depth(double wd_part_mm, double wd_gripper_mm, double dof_part_um,
                                    double dof_gripper_um) {
  InterObjectDepth d;
  d.z_io_um = std::abs(wd_part_mm - wd_gripper_mm) * 1000.0;  // eq. 4.24
  d.uncertainty_um = 0.5 * std::hypot(dof_part_um, dof_gripper_um);
  return d;
}

}  // namespace semservo::vision
