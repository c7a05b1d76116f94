/// Fuzzes image file loading as `semservo analyze` does it: the bytes are written to a file,
/// read with io::read_image (which every analyze command uses), kept if 8- or 16-bit, then
/// scored with the SNR estimator and every sharpness function (exceptions are the CLI's
/// "reported error" path). io::read_tiff_info and io::read_frame_tiff (header JSON in the TIFF
/// description) get the same bytes. Invariants: no crash, no sanitizer report; a successful read
/// gives a non-empty image. Decoded images are limited to 4 Mpixel (OPENCV_IO_MAX_IMAGE_PIXELS) so
/// a header claiming a huge size is refused by OpenCV instead of exhausting the fuzzer's memory.
#include <cstdint>
#include <cstdlib>
#include <exception>

#include <opencv2/imgcodecs.hpp>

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
  auto read = io::read_image(path);
  if (!read) return;  // the CLI reports the reader's message
  if (read->empty()) fuzz::fail("read_image succeeded with an empty image");
  const cv::Mat img = std::move(read).value();
  if (img.depth() != CV_8U && img.depth() != CV_16U) return;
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
  (void)io::read_tiff_info(path);
  if (auto f = io::read_frame_tiff(path)) {
    if (!*f || (*f)->image.empty()) fuzz::fail("read_frame_tiff succeeded without pixels");
  }
  return 0;
}
