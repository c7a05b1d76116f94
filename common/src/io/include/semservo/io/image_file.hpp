#pragma once
/// Image files: TIFF written with libtiff so Fiji/ImageJ read the pixel size (resolution tags
/// plus an ImageJ-style ImageDescription with unit=micron) and semservo reads back the full
/// frame header (one `semservo={json}` line in the same description); PNG/TIFF read via OpenCV.
#include <string>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"

namespace semservo::io {

/// Writes a frame as an 8- or 16-bit greyscale TIFF. `bits` 0 keeps the frame's depth; an
/// 8-bit frame written at 16 bit is scaled by 257 (full range), a 16-bit frame written at
/// 8 bit is divided by 257. The header goes into the metadata (`frame`), and `extra`, when not
/// null, beside it (`extra`). A failed write (full disk, no permission) names the path and the
/// system's reason and leaves no partial file behind.
core::Status write_frame_tiff(const std::string& path, const core::Frame& frame, int bits = 0,
                              const nlohmann::json& extra = nullptr);

/// Writes a single-channel CV_8U, CV_16U or CV_32F image as TIFF. `pixel_size_nm` <= 0 writes no
/// resolution. `metadata` (any JSON object) is stored on the description's `semservo=` line.
core::Status write_tiff(const std::string& path, const cv::Mat& image, double pixel_size_nm,
                        const nlohmann::json& metadata = nlohmann::json::object());

/// Writes a 32-bit float TIFF (e.g. depth maps, in whatever unit `metadata["unit"]` says).
core::Status write_float_tiff(const std::string& path, const cv::Mat& image,
                              double pixel_size_nm = 0,
                              const nlohmann::json& metadata = nlohmann::json::object());

/// Writes an image as PNG (encoded in memory, then written and closed with every error checked,
/// which cv::imwrite does not do for the last buffered block). Errors name the path and reason.
core::Status write_png(const std::string& path, const cv::Mat& image);

/// Reads a greyscale PNG or TIFF keeping its depth (CV_8UC1, CV_16UC1, or CV_32FC1 for float
/// TIFF). Colour images are converted to grey. Errors start with the path: not_found "no such
/// file"; invalid_argument "is a directory", "cannot read as an image (...)", or the depth.
core::Result<cv::Mat> read_image(const std::string& path);

/// What a semservo TIFF says about itself.
struct TiffInfo {
  int width = 0, height = 0, bits = 0;
  bool is_float = false;
  double pixel_size_nm = 0;  ///< from XResolution and the description's unit; 0 if absent
  std::string description;   ///< raw ImageDescription
  nlohmann::json metadata;   ///< the `semservo=` JSON line, or null
};
core::Result<TiffInfo> read_tiff_info(const std::string& path);

/// Frame header <-> JSON (field names as in FrameHeader).
nlohmann::json header_to_json(const core::FrameHeader& h);
core::FrameHeader header_from_json(const nlohmann::json& j);

/// Reads a frame written by write_frame_tiff (pixels and header).
core::Result<core::FramePtr> read_frame_tiff(const std::string& path);

}  // namespace semservo::io
