#pragma once
/// The one reader of a rectangle given as text, "x,y,w,h" in pixels, as the CLI's --roi, the
/// tasks' roi/anchor parameters and the experiments take it.
#include <string_view>

#include <opencv2/core/types.hpp>

#include "semservo/core/error.hpp"

namespace semservo::io {

/// "x,y,w,h" (four integers, blanks allowed around each) -> rectangle; empty text -> empty
/// rectangle (callers read it as "the whole image"). Refuses anything else, and x or y < 0 or
/// w or h <= 0, with invalid_argument "<what> '<text>' is not x,y,w,h in pixels ...".
core::Result<cv::Rect> parse_rect(std::string_view text, std::string_view what = "region");

}  // namespace semservo::io
