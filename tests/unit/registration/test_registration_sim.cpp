// Keypoint homography against the simulated SEM's true drift (gold on carbon, `thesis` drift
// preset, 512x512 frames 30 s apart): the thesis' 8-degree-of-freedom model fitted on the ORB
// corners' own positions was off by 0.21-0.41 px at the image centre; with the sub-pixel
// correspondence step it must stay within 0.1 px.
#include <catch2/catch.hpp>

#include <cmath>
#include <memory>
#include <stdexcept>

#include "drift_rig.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/registration.hpp"

using namespace semservo;

using experiments::DriftRig;

TEST_CASE(
    "keypoint homography on simulator drift frames: RMS <= 0.1 px with sub-pixel correspondences",
    "[unit][sim]") {
  DriftRig rig(20000, 17);
  auto [ref, t0] = rig.acquire();
  vision::RegistrationOptions o;
  o.method = vision::RegistrationMethod::Orb;
  o.keypoints.model = "homography";
  vision::RegistrationOptions corners = o;
  corners.keypoints.subpixel = false;
  vision::Registrar reg(o), reg_corners(corners);
  reg.set_reference(ref);
  reg_corners.set_reference(ref);
  double se = 0, se_corners = 0;
  const int frames = 10;
  for (int k = 1; k <= frames; ++k) {
    rig.world->advance_time_s(30.0);
    auto [cur, tk] = rig.acquire();
    const cv::Point2d t = tk - t0;
    const vision::Registration r = reg.register_frame(cur);
    INFO("frame " << k << ": " << r.reason);
    REQUIRE(r.ok);
    CHECK(r.inliers >= 30);
    se += std::pow(r.dx_px - t.x, 2) + std::pow(r.dy_px - t.y, 2);
    const vision::Registration c = reg_corners.register_frame(cur);
    se_corners += c.ok ? std::pow(c.dx_px - t.x, 2) + std::pow(c.dy_px - t.y, 2) : 100;
  }
  const double rms = std::sqrt(se / frames), rms_corners = std::sqrt(se_corners / frames);
  INFO("RMS " << rms << " px; corners only " << rms_corners << " px");
  CHECK(rms <= 0.1);
  // The step must be what makes the difference, not an easy sequence.
  CHECK(rms < rms_corners);
}
