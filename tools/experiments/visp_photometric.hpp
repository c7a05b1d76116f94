#pragma once
// ViSP's photometric visual servo (vpFeatureLuminance + vpServo) behind a ViSP-free interface.
// ViSP 3.5's headers do not compile as C++20 (template-id constructors), so its one translation
// unit, visp_photometric.cpp, is built as C++17 and this header keeps to C++17 and OpenCV.
#include <array>
#include <memory>
#include <string>

#include <opencv2/core.hpp>

namespace semservo::experiments {

/// Photometric visual servoing with ViSP under a parallel projection (the mapping is explained in
/// visp_photometric.cpp and docs/results/servo.md, "Beside ViSP").
class VispPhotometric {
 public:
  /// `desired`: I*, single channel with values in 0..255 (8-bit frames, CV_8U or CV_32F).
  /// `px_per_um`: the calibrated cVp, image shift (px) per stage displacement (um), row-major.
  /// `pixel_um`: the nominal pixel size. `lambda`: vpServo's gain. Throws std::invalid_argument.
  VispPhotometric(const cv::Mat& desired, const std::array<double, 4>& px_per_um, double pixel_um,
                  double lambda);
  ~VispPhotometric();
  VispPhotometric(const VispPhotometric&) = delete;
  VispPhotometric& operator=(const VispPhotometric&) = delete;

  /// Tells the current frame (same size as I*), asks the stage displacement (um) of this
  /// iteration: vpServo::computeControlLaw() for the two joints.
  std::array<double, 2> step(const cv::Mat& current);

  /// "3.5.0": the ViSP this was built against.
  static std::string version();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace semservo::experiments
