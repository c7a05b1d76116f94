// What the per-frame engines cache (reference spectra, keypoints, the log-polar spectrum and the
// refinement's template) gives the result the one-shot form gives, a new reference replaces it,
// and the accuracy the fast paths rely on, against ground truth.
#include <catch2/catch.hpp>

#include <cmath>
#include <random>
#include <vector>

#include "../../../common/src/vision/registration_engines.hpp"  // the matcher under test
#include "semservo/vision/registration.hpp"
#include "synthetic_sem.hpp"

using namespace semservo::vision;
namespace syn = semservo::testing;

namespace {

struct RotatedPair {
  cv::Mat ref, cur;
  double angle_deg, tx, ty;
};

/// Reference at 18 dB, current rotated, shifted within +-8 px, at 16 dB with 12 % brightness and
/// contrast changes (the held-out style of the rotation tests).
std::vector<RotatedPair> rotated_pairs(std::uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> t(-8, 8);
  std::vector<RotatedPair> pairs;
  int i = 0;
  for (double a : {-4.5, -1.7, -0.3, 0.25, 1.2, 3.8}) {
    const cv::Mat render = syn::render_gold_on_carbon(760, seed + static_cast<std::uint32_t>(i++));
    const double tx = t(rng), ty = t(rng);
    const cv::Mat ref = syn::degrade(syn::crop_centre(render, 512), 18, 1.0, 1.0, rng);
    const cv::Mat cur = syn::degrade(syn::rotate_translate_crop(render, 512, a, tx, ty, nullptr),
                                     16, 1.12, 0.88, rng);
    pairs.push_back({ref, cur, a, tx, ty});
  }
  return pairs;
}

RegistrationOptions with(RegistrationMethod m) {
  RegistrationOptions o;
  o.method = m;
  return o;
}

void check_same(const Registration& a, const Registration& b) {
  REQUIRE(a.ok == b.ok);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) CHECK(a.H(i, j) == Approx(b.H(i, j)).margin(1e-9));
  CHECK(a.confidence == Approx(b.confidence).margin(1e-9));
}

}  // namespace

TEST_CASE("log-polar on rotation pairs: rotation within 0.005 deg, translation within 0.02 px",
          "[unit]") {
  double worst_deg = 0, worst_px = 0;
  for (const auto& p : rotated_pairs(4100)) {
    const Registration r = register_images(p.ref, p.cur, with(RegistrationMethod::LogPolar));
    INFO("angle " << p.angle_deg << ": " << r.reason);
    REQUIRE(r.ok);
    worst_deg = std::max(worst_deg, std::abs(r.rotation_deg - p.angle_deg));
    worst_px = std::max(worst_px, std::hypot(r.dx_px - p.tx, r.dy_px - p.ty));
  }
  INFO("worst " << worst_deg << " deg, " << worst_px << " px");
  CHECK(worst_deg <= 0.005);
  CHECK(worst_px <= 0.02);
}

TEST_CASE("log-polar, cached per frame, gives the one-shot result, a new reference replaces it",
          "[unit]") {
  const auto a = rotated_pairs(4200);
  const auto b = rotated_pairs(4300);
  Registrar reg(with(RegistrationMethod::LogPolar));
  reg.set_reference(a[0].ref);
  // Frames of other pairs share nothing with a[0]'s reference: refused alike, cache or not.
  for (const auto& p : {a[1], a[0], a[4], a[0]}) {
    INFO("angle " << p.angle_deg);
    check_same(reg.register_frame(p.cur),
               register_log_polar(a[0].ref, p.cur, {}, LogPolarOptions{}, {}));
  }
  reg.set_reference(b[2].ref);
  const Registration r = reg.register_frame(b[2].cur);
  check_same(r, register_log_polar(b[2].ref, b[2].cur, {}, LogPolarOptions{}, {}));
  REQUIRE(r.ok);
  CHECK(std::abs(r.rotation_deg - b[2].angle_deg) <= 0.005);
  // An ROI is cached with the reference as well.
  RegistrationOptions o = with(RegistrationMethod::LogPolar);
  o.roi = cv::Rect(64, 96, 320, 288);
  Registrar roi(o);
  roi.set_reference(a[3].ref);
  for (int k = 0; k < 2; ++k)
    check_same(roi.register_frame(a[3].cur),
               register_log_polar(a[3].ref, a[3].cur, o.roi, LogPolarOptions{}, {}));
}

TEST_CASE("log-polar on a pure-translation drift sequence: RMS within 0.02 px", "[unit]") {
  // No rotation: every pixel of the refinement's warp shares one sub-pixel phase.
  const auto s = syn::make_drift_sequence(512, 6, 10.0, 15.0, 20.0, 4050);
  Registrar reg(with(RegistrationMethod::LogPolar));
  reg.set_reference(s.frames[0]);
  double se = 0;
  for (size_t k = 1; k < s.frames.size(); ++k) {
    const Registration r = reg.register_frame(s.frames[k]);
    REQUIRE(r.ok);
    CHECK(std::abs(r.rotation_deg) <= 0.005);
    se += std::pow(r.dx_px - s.truth[k].x, 2) + std::pow(r.dy_px - s.truth[k].y, 2);
  }
  const double rms = std::sqrt(se / (s.frames.size() - 1));
  INFO("RMS " << rms << " px");
  CHECK(rms <= 0.02);
}

TEST_CASE("the log-polar spectrum's half-turn: a pair turned by 180 deg and more is registered",
          "[unit]") {
  std::mt19937 rng(12);
  const cv::Mat render = syn::render_gold_on_carbon(760, 4400);
  const cv::Mat ref = syn::degrade(syn::crop_centre(render, 512), 18, 1, 1, rng);
  for (double a : {178.5, -177.0}) {
    const cv::Mat cur =
        syn::degrade(syn::rotate_translate_crop(render, 512, a, 2.5, -1.5, nullptr), 17, 1, 1, rng);
    const Registration r = register_images(ref, cur, with(RegistrationMethod::LogPolar));
    INFO("angle " << a << ": " << r.reason);
    REQUIRE(r.ok);
    CHECK(std::abs(std::remainder(r.rotation_deg - a, 360.0)) <= 0.01);
    CHECK(std::hypot(r.dx_px - 2.5, r.dy_px + 1.5) <= 0.05);
  }
}

TEST_CASE("phase correlation: sub-pixel error against known shifts stays within 0.02 px",
          "[unit]") {
  const auto s = syn::make_drift_sequence(512, 12, 10.0, 15.0, 20.0, 4500);
  PhaseCorrelator pc;
  pc.set_reference(s.frames[0]);
  double worst = 0, se = 0;
  for (size_t k = 1; k < s.frames.size(); ++k) {
    const Registration r = pc.estimate(s.frames[k]);
    REQUIRE(r.ok);
    const double e = std::hypot(r.dx_px - s.truth[k].x, r.dy_px - s.truth[k].y);
    worst = std::max(worst, e);
    se += e * e;
  }
  INFO("worst " << worst << " px, RMS " << std::sqrt(se / (s.frames.size() - 1)));
  CHECK(worst <= 0.02);
  CHECK(std::sqrt(se / (s.frames.size() - 1)) <= 0.01);
}

TEST_CASE("phase correlation and keypoints: a new reference replaces the cached one", "[unit]") {
  const auto a = syn::make_drift_sequence(256, 3, 6.0, 18.0, 18.0, 4600);
  const auto b = syn::make_drift_sequence(256, 3, 6.0, 18.0, 18.0, 4700);
  PhaseCorrelator pc;
  pc.set_reference(a.frames[0]);
  pc.estimate(a.frames[1]);
  pc.set_reference(b.frames[0]);
  PhaseCorrelator fresh;
  check_same(pc.estimate(b.frames[2]), fresh.estimate(b.frames[0], b.frames[2]));
  for (auto m : {RegistrationMethod::Orb, RegistrationMethod::Sift, RegistrationMethod::Phase}) {
    INFO(registration_method_name(m));
    Registrar reg(with(m));
    reg.set_reference(a.frames[0]);
    const Registration first = reg.register_frame(a.frames[1]);
    check_same(first, register_images(a.frames[0], a.frames[1], with(m)));
    reg.set_reference(b.frames[0]);
    const Registration r = reg.register_frame(b.frames[1]);
    check_same(r, register_images(b.frames[0], b.frames[1], with(m)));
    REQUIRE(r.ok);
    CHECK(std::hypot(r.dx_px - b.truth[1].x, r.dy_px - b.truth[1].y) <= 0.2);
  }
}

TEST_CASE("the binary matcher gives cv::BFMatcher's two nearest neighbours (ORB, AKAZE)",
          "[unit]") {
  cv::Mat img;
  syn::render_gold_on_carbon(384, 4800).convertTo(img, CV_8U, 255.0);
  const cv::Ptr<cv::Feature2D> detectors[] = {cv::ORB::create(400), cv::AKAZE::create()};
  for (const auto& f : detectors) {
    std::vector<cv::KeyPoint> k1, k2;
    cv::Mat d1, d2;
    f->detectAndCompute(img, cv::noArray(), k1, d1);
    f->detectAndCompute(syn::crop_centre(img, 300), cv::noArray(), k2, d2);
    INFO(d1.cols << "-byte descriptors");
    REQUIRE(d1.rows > 50);
    std::vector<std::vector<cv::DMatch>> ref;
    cv::BFMatcher(cv::NORM_HAMMING).knnMatch(d1, d2, ref, 2);
    const auto got = semservo::vision::detail::knn2_hamming(d1, d2);
    REQUIRE(got.size() == ref.size());
    for (size_t i = 0; i < ref.size(); ++i) {
      REQUIRE(got[i].size() == 2);
      CHECK(got[i][0].queryIdx == static_cast<int>(i));
      CHECK(got[i][0].distance == ref[i][0].distance);
      CHECK(got[i][1].distance == ref[i][1].distance);
      if (ref[i][0].distance < ref[i][1].distance) CHECK(got[i][0].trainIdx == ref[i][0].trainIdx);
    }
  }
}
