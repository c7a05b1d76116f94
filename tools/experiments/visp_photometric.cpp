// ViSP's photometric visual servo under a parallel projection (C++17: ViSP 3.5's headers).
//
// ViSP's luminance feature is written for a perspective camera; the SEM at these magnifications
// projects in parallel: a specimen point X um from the axis lies at u = u0 + X / p (p the pixel
// size in um). The camera given to ViSP has px = py = f = 1 / p and Z = 1 at every pixel, so
// ViSP's normalised coordinates are specimen micrometres and its translational columns Ix / Z,
// Iy / Z are the parallel-projection interaction of an in-plane translation. The columns a
// parallel projection has not (vz, a zoom about the centre; wx, wy, perspective tilts) and wz
// (the stage does not rotate) are removed by the robot Jacobian: the stage is a two-joint robot
// (vpServo::EYEINHAND_L_cVe_eJe, cVe = I, eJe = -J / f in the vx, vy rows and 0 elsewhere, J the
// calibrated px/um matrix), since a camera moving by v um sees the content move by -f v px and
// the stage moving by d um moves it by J d px. vpServo's law returns the stage displacement
// q = -lambda (L eJe)^+ (I - I*), with L at I* (vpServo::DESIRED, as ViSP's photometric example).
#include "visp_photometric.hpp"

#include <algorithm>
#include <stdexcept>
#include <string>

#include <visp3/core/vpCameraParameters.h>
#include <visp3/core/vpConfig.h>
#include <visp3/core/vpImage.h>
#include <visp3/core/vpVelocityTwistMatrix.h>
#include <visp3/visual_features/vpFeatureLuminance.h>
#include <visp3/vs/vpServo.h>

namespace semservo::experiments {

namespace {

void to_visp(const cv::Mat& img, vpImage<unsigned char>& out) {
  if (img.empty() || img.channels() != 1)
    throw std::invalid_argument("VispPhotometric: need a non-empty single-channel image");
  double lo = 0, hi = 0;
  cv::minMaxLoc(img, &lo, &hi);
  if (lo < 0 || hi > 255)
    throw std::invalid_argument(
        "VispPhotometric: ViSP's luminance feature takes 8-bit images; "
        "this one spans " +
        std::to_string(lo) + ".." + std::to_string(hi));
  cv::Mat u8;
  img.convertTo(u8, CV_8U);
  out.resize(static_cast<unsigned>(u8.rows), static_cast<unsigned>(u8.cols));
  for (int r = 0; r < u8.rows; ++r)
    std::copy_n(u8.ptr<unsigned char>(r), u8.cols, out[static_cast<unsigned>(r)]);
}

}  // namespace

struct VispPhotometric::Impl {
  int rows = 0, cols = 0;
  vpCameraParameters cam;
  vpImage<unsigned char> image;
  vpFeatureLuminance s, s_star;
  vpMatrix eJe = vpMatrix(6, 2, 0.0);  // not braces: vpMatrix{...} is a list of elements
  vpServo task;
};

VispPhotometric::VispPhotometric(const cv::Mat& desired, const std::array<double, 4>& J,
                                 double pixel_um, double lambda)
    : impl_(std::make_unique<Impl>()) {
  if (!(pixel_um > 0) || !(lambda > 0))
    throw std::invalid_argument("VispPhotometric: pixel size and gain must be > 0");
  Impl& m = *impl_;
  m.rows = desired.rows;
  m.cols = desired.cols;
  const double f = 1.0 / pixel_um;  // px per um
  m.cam.initPersProjWithoutDistortion(f, f, desired.cols / 2.0, desired.rows / 2.0);
  to_visp(desired, m.image);
  for (vpFeatureLuminance* s : {&m.s, &m.s_star}) {
    s->init(static_cast<unsigned>(desired.rows), static_cast<unsigned>(desired.cols), 1.0);
    s->setCameraParameters(m.cam);
    s->buildFrom(m.image);
  }
  m.task.setServo(vpServo::EYEINHAND_L_cVe_eJe);
  m.task.setInteractionMatrixType(vpServo::DESIRED, vpServo::PSEUDO_INVERSE);
  m.task.setLambda(lambda);
  for (unsigned r = 0; r < 2; ++r)
    for (unsigned c = 0; c < 2; ++c) m.eJe[r][c] = -J[2 * r + c] / f;
  m.task.addFeature(m.s, m.s_star);
}

VispPhotometric::~VispPhotometric() = default;

std::array<double, 2> VispPhotometric::step(const cv::Mat& current) {
  Impl& m = *impl_;
  if (current.rows != m.rows || current.cols != m.cols)
    throw std::invalid_argument("VispPhotometric: current and desired images differ in size");
  to_visp(current, m.image);
  m.s.buildFrom(m.image);
  // The robot's twist and Jacobian, told at every iteration as vpServo expects from a robot.
  m.task.set_cVe(vpVelocityTwistMatrix());  // identity
  m.task.set_eJe(m.eJe);
  const vpColVector q = m.task.computeControlLaw();  // joint displacement = stage um
  return {q[0], q[1]};
}

std::string VispPhotometric::version() {
  return std::to_string(VISP_VERSION_MAJOR) + "." + std::to_string(VISP_VERSION_MINOR) + "." +
         std::to_string(VISP_VERSION_PATCH);
}

}  // namespace semservo::experiments
