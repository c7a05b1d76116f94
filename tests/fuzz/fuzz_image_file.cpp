/// Fuzzes image file loading as `semservo analyze` does it: the bytes are written to a file,
/// decoded with cv::imread(IMREAD_UNCHANGED), checked and converted like the CLI's read_grey
/// (8/16-bit, 1/3/4 channels), then scored with the SNR estimator and every sharpness function
/// (exceptions are the CLI's "reported error" path). The library readers io::read_image,
/// io::read_tiff_info and io::read_frame_tiff (header JSON in the TIFF description) get the same
/// bytes. Invariants: no crash, no sanitizer report; a successful read gives a non-empty image.
/// Decoded images are limited to 4 Mpixel (OPENCV_IO_MAX_IMAGE_PIXELS) so a header claiming a
/// huge size is refused by OpenCV instead of exhausting the fuzzer's memory.
#include <cstdint>
#include <cstdlib>
#include <exception>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "fuzz_common.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

using namespace semservo;

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  ::setenv("OPENCV_IO_MAX_IMAGE_PIXELS", "4194304", 1);
  cv::setNumThreads(1);
  return 0;
}

namespace {
void analyze_like_cli(const std::string& path) {
  cv::Mat img;
  try {
    img = cv::imread(path, cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception&) {
    return;  // the CLI reports "cannot decode"
  }
  if (img.empty()) return;
  if (img.depth() != CV_8U && img.depth() != CV_16U) return;
  if (img.channels() == 3) cv::cvtColor(img, img, cv::COLOR_BGR2GRAY);
  if (img.channels() == 4) cv::cvtColor(img, img, cv::COLOR_BGRA2GRAY);
  if (img.channels() != 1) return;
  try {
    (void)vision::estimate_snr(img, {});
  } catch (const std::exception&) {
  }
  for (auto f : vision::all_sharpness_functions()) {
    try {
      (void)vision::sharpness(img, f);
    } catch (const std::exception&) {
    }
  }
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string path = fuzz::write_scratch("input.img", data, size);
  analyze_like_cli(path);
  if (auto m = io::read_image(path)) {
    if (m->empty()) fuzz::fail("read_image succeeded with an empty image");
  }
  (void)io::read_tiff_info(path);
  if (auto f = io::read_frame_tiff(path)) {
    if (!*f || (*f)->image.empty()) fuzz::fail("read_frame_tiff succeeded without pixels");
  }
  return 0;
}
