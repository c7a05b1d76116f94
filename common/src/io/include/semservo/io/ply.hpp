#pragma once
/// Height maps as ASCII PLY (Stanford polygon file: MeshLab, CloudCompare, Blender read it):
/// one vertex per pixel with a finite height, grey texture as vertex colour, optionally the
/// surface as two triangles per pixel square.
#include <string>

#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"

namespace semservo::io {

struct PlyOptions {
  double pixel_size_um = 0;  ///< x, y = column, row times this, in um; <= 0: x, y in pixels
  bool mesh = false;         ///< faces: two triangles per pixel square of finite heights
  bool y_up = false;         ///< y = -row, so a viewer shows the surface the way up of the image
};

/// Writes `height_um` (CV_32F, non-finite = no vertex) with `texture` (CV_8U, same size) as the
/// vertices' grey. Errors name the path and the system's reason; a failed write leaves no file.
core::Status write_height_ply(const std::string& path, const cv::Mat& height_um,
                              const cv::Mat& texture, const PlyOptions& options);

}  // namespace semservo::io
