// Registration accuracy against ground truth: sign convention, sub-pixel translation, rotation,
// refusal on noise, ROI use, consensus, the rotation guard of the default, engine reuse.
#include <catch2/catch.hpp>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/csv.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo_test/artimagen.hpp"
#include "synthetic_sem.hpp"

using namespace semservo::vision;
using semservo::testing::make_drift_sequence;

namespace {

RegistrationOptions with(RegistrationMethod m) {
  RegistrationOptions o;
  o.method = m;
  return o;
}

double rms_error(const semservo::testing::DriftSequence& s, RegistrationMethod m,
                 int* refused = nullptr) {
  Registrar reg(with(m));
  reg.set_reference(s.frames[0]);
  double se = 0;
  int n = 0;
  for (size_t k = 1; k < s.frames.size(); ++k) {
    const Registration r = reg.register_frame(s.frames[k]);
    if (!r.ok) {
      if (refused) ++*refused;
      se += 100;  // a refusal on a good frame counts as a 10 px error
      ++n;
      continue;
    }
    se += std::pow(r.dx_px - s.truth[k].x, 2) + std::pow(r.dy_px - s.truth[k].y, 2);
    ++n;
  }
  return std::sqrt(se / n);
}

std::filesystem::path artimagen_dir() { return semservo::test::artimagen_dir(); }

cv::Mat integer_shift(const cv::Mat& img, int dx, int dy) {
  const cv::Mat A = (cv::Mat_<double>(2, 3) << 1, 0, dx, 0, 1, dy);
  cv::Mat out;
  cv::warpAffine(img, out, A, img.size(), cv::INTER_NEAREST, cv::BORDER_REFLECT);
  return out;
}

}  // namespace

TEST_CASE("method names round-trip and bad names are rejected", "[unit]") {
  for (const auto& n : registration_method_names())
    CHECK(registration_method_name(parse_registration_method(n)) == n);
  CHECK_THROWS_WITH(parse_registration_method("fourier"), Catch::Contains("fourier"));
}

TEST_CASE("sign convention: current(x, y) = reference(x - dx, y - dy) for every method", "[unit]") {
  std::mt19937 rng(7);
  const cv::Mat clean = semservo::testing::render_gold_on_carbon(256, 11);
  cv::Mat ref;
  clean.convertTo(ref, CV_8U, 255.0);
  // Content moves 5 px right and 3 px up.
  const cv::Mat cur = integer_shift(ref, 5, -3);
  REQUIRE(cur.at<uchar>(100, 105) == ref.at<uchar>(103, 100));  // at<>(y, x)
  for (auto m : {RegistrationMethod::Phase, RegistrationMethod::LogPolar, RegistrationMethod::Orb,
                 RegistrationMethod::Akaze, RegistrationMethod::Sift, RegistrationMethod::FastBrief,
                 RegistrationMethod::Consensus}) {
    INFO(registration_method_name(m));
    const Registration r = register_images(ref, cur, with(m));
    REQUIRE(r.ok);
    CHECK(r.dx_px == Approx(5).margin(0.05));
    CHECK(r.dy_px == Approx(-3).margin(0.05));
    CHECK(r.H(0, 2) == Approx(5).margin(0.1));  // H maps reference px to current px
    CHECK(r.H(1, 2) == Approx(-3).margin(0.1));
    CHECK(r.rotation_deg == Approx(0).margin(0.05));
    CHECK(r.scale == Approx(1).margin(0.002));
  }
}

TEST_CASE("rotation sign: positive is counter-clockwise on screen, H maps reference to current",
          "[unit]") {
  const cv::Mat render = semservo::testing::render_gold_on_carbon(400, 21);
  cv::Matx23d truth;
  const cv::Mat cur_f = semservo::testing::rotate_translate_crop(render, 256, 3.0, 0, 0, &truth);
  const cv::Mat ref_f = semservo::testing::crop_centre(render, 256);
  cv::Mat ref, cur;
  ref_f.convertTo(ref, CV_8U, 255.0);
  cur_f.convertTo(cur, CV_8U, 255.0);
  // getRotationMatrix2D(+3 deg): H(0,1) = +sin(3 deg), a point right of centre moves up on screen.
  REQUIRE(truth(0, 1) > 0);
  for (auto m : {RegistrationMethod::LogPolar, RegistrationMethod::Orb, RegistrationMethod::Sift}) {
    INFO(registration_method_name(m));
    const Registration r = register_images(ref, cur, with(m));
    REQUIRE(r.ok);
    CHECK(r.rotation_deg == Approx(3.0).margin(0.05));
    CHECK(r.H(0, 1) == Approx(truth(0, 1)).margin(0.002));
    CHECK(r.H(1, 0) == Approx(truth(1, 0)).margin(0.002));
  }
}

TEST_CASE(
    "phase correlation: sub-pixel RMS <= 0.05 px at 15-20 dB with 15% brightness/contrast changes",
    "[unit]") {
  const auto s = make_drift_sequence(512, 11, 12.0, 15.0, 20.0, 1234);
  int refused = 0;
  const double rms = rms_error(s, RegistrationMethod::Phase, &refused);
  INFO("RMS " << rms << " px");
  CHECK(refused == 0);
  CHECK(rms <= 0.05);
}

TEST_CASE("phase correlation on a 256 px sequence at 15 dB", "[unit]") {
  const auto s = make_drift_sequence(256, 11, 6.0, 15.0, 15.0, 99);
  const double rms = rms_error(s, RegistrationMethod::Phase);
  INFO("RMS " << rms << " px");
  CHECK(rms <= 0.05);
}

TEST_CASE("keypoint registration: RMS <= 0.2 px at 15-20 dB for ORB, AKAZE, SIFT, FAST+BRIEF",
          "[unit]") {
  const auto s = make_drift_sequence(512, 6, 12.0, 15.0, 20.0, 4321);
  for (auto m : {RegistrationMethod::Orb, RegistrationMethod::Akaze, RegistrationMethod::Sift,
                 RegistrationMethod::FastBrief}) {
    int refused = 0;
    const double rms = rms_error(s, m, &refused);
    INFO(registration_method_name(m) << " RMS " << rms << " px");
    CHECK(refused == 0);
    CHECK(rms <= 0.2);
  }
}

TEST_CASE(
    "keypoints with the thesis' full homography and translation refinement stay within 0.2 px",
    "[unit]") {
  const auto s = make_drift_sequence(512, 6, 12.0, 15.0, 20.0, 555);
  RegistrationOptions o = with(RegistrationMethod::Orb);
  o.keypoints.model = "homography";
  Registrar reg(o);
  reg.set_reference(s.frames[0]);
  double se = 0;
  for (size_t k = 1; k < s.frames.size(); ++k) {
    const Registration r = reg.register_frame(s.frames[k]);
    REQUIRE(r.ok);
    se += std::pow(r.dx_px - s.truth[k].x, 2) + std::pow(r.dy_px - s.truth[k].y, 2);
  }
  const double rms = std::sqrt(se / (s.frames.size() - 1));
  INFO("RMS " << rms);
  CHECK(rms <= 0.2);
}

TEST_CASE("rotation up to 5 deg at 15-20 dB: log-polar and keypoints within 0.05 deg", "[unit]") {
  std::mt19937 rng(77);
  std::uniform_real_distribution<double> t(-8, 8);
  const double angles[] = {-5.0, -2.2, 0.7, 3.3, 5.0};
  int i = 0;
  for (double a : angles) {
    const cv::Mat render = semservo::testing::render_gold_on_carbon(760, 300 + i++);
    cv::Matx23d truth;
    const double tx = t(rng), ty = t(rng);
    const cv::Mat cur_f = semservo::testing::rotate_translate_crop(render, 512, a, tx, ty, &truth);
    const cv::Mat ref_f = semservo::testing::crop_centre(render, 512);
    const cv::Mat ref = semservo::testing::degrade(ref_f, 18, 1.0, 1.0, rng);
    const cv::Mat cur = semservo::testing::degrade(cur_f, 16, 1.12, 0.88, rng);
    for (auto m :
         {RegistrationMethod::LogPolar, RegistrationMethod::Orb, RegistrationMethod::Sift}) {
      INFO(registration_method_name(m) << " angle " << a);
      const Registration r = register_images(ref, cur, with(m));
      REQUIRE(r.ok);
      CHECK(std::abs(r.rotation_deg - a) <= 0.05);
      CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) <= 0.2);
      if (m == RegistrationMethod::LogPolar) CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) <= 0.05);
    }
  }
}

TEST_CASE("pure noise is refused, real 10 dB frames are accepted", "[unit]") {
  std::mt19937 rng(5);
  const cv::Mat clean = semservo::testing::render_gold_on_carbon(512, 42);
  const cv::Mat ref = semservo::testing::degrade(clean, 18, 1, 1, rng);
  double max_noise_significance = 0, min_real_significance = 1e9;
  for (int trial = 0; trial < 6; ++trial) {
    cv::Mat noise(512, 512, CV_8U);
    cv::randn(noise, 128, 30);
    if (trial % 2) cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.0);  // band-limited noise too
    const Registration r = register_images(ref, noise, with(RegistrationMethod::Phase));
    CHECK_FALSE(r.ok);
    CHECK_THAT(r.reason, Catch::Contains("significan"));
    max_noise_significance = std::max(max_noise_significance, r.confidence);
    const cv::Mat shifted = semservo::testing::fourier_shift(clean, 3.3 + trial, -2.7);
    const cv::Mat real10 = semservo::testing::degrade(shifted, 10, 1.1, 0.9, rng);
    const Registration g = register_images(ref, real10, with(RegistrationMethod::Phase));
    CHECK(g.ok);
    CHECK(g.dx_px == Approx(3.3 + trial).margin(0.1));
    min_real_significance = std::min(min_real_significance, g.confidence);
  }
  INFO("noise significance max " << max_noise_significance << ", 10 dB min "
                                 << min_real_significance);
  CHECK(max_noise_significance < PhaseCorrelationOptions{}.min_peak_significance);
  CHECK(min_real_significance > PhaseCorrelationOptions{}.min_peak_significance);
  cv::Mat noise(512, 512, CV_8U);
  cv::randn(noise, 128, 30);
  for (auto m :
       {RegistrationMethod::LogPolar, RegistrationMethod::Orb, RegistrationMethod::Consensus}) {
    INFO(registration_method_name(m));
    const Registration r = register_images(ref, noise, with(m));
    CHECK_FALSE(r.ok);
    CHECK_FALSE(r.reason.empty());
    CHECK(r.dx_px == 0);
  }
  // A constant frame (blanked beam) is refused, not divided by zero.
  const Registration c = register_images(ref, cv::Mat(512, 512, CV_8U, cv::Scalar(90)),
                                         with(RegistrationMethod::Phase));
  CHECK_FALSE(c.ok);
  CHECK_THAT(c.reason, Catch::Contains("constant"));
}

TEST_CASE("ROI: only the region is registered, H stays in full-image coordinates", "[unit]") {
  std::mt19937 rng(9);
  const cv::Mat a = semservo::testing::render_gold_on_carbon(512, 61);
  const cv::Mat ref = semservo::testing::degrade(a, 20, 1, 1, rng);
  // Left half moves by (2.25, 1.5), right half by (-4, 3): a region that drifts on its own.
  const cv::Mat left =
      semservo::testing::degrade(semservo::testing::fourier_shift(a, 2.25, 1.5), 20, 1, 1, rng);
  const cv::Mat right =
      semservo::testing::degrade(semservo::testing::fourier_shift(a, -4, 3), 20, 1, 1, rng);
  cv::Mat cur = right.clone();
  left(cv::Rect(0, 0, 256, 512)).copyTo(cur(cv::Rect(0, 0, 256, 512)));
  for (auto m :
       {RegistrationMethod::Phase, RegistrationMethod::Orb, RegistrationMethod::LogPolar}) {
    INFO(registration_method_name(m));
    RegistrationOptions o = with(m);
    o.roi = cv::Rect(20, 40, 200, 300);
    Registration r = register_images(ref, cur, o);
    REQUIRE(r.ok);
    CHECK(r.dx_px == Approx(2.25).margin(0.1));
    CHECK(r.dy_px == Approx(1.5).margin(0.1));
    // H is in full-image coordinates: the ROI's corner moves with the ROI.
    const cv::Vec3d corner = r.H * cv::Vec3d(20, 40, 1);
    CHECK(corner[0] / corner[2] == Approx(20 + 2.25).margin(0.15));
    CHECK(corner[1] / corner[2] == Approx(40 + 1.5).margin(0.15));
    o.roi = cv::Rect(300, 100, 200, 300);
    r = register_images(ref, cur, o);
    REQUIRE(r.ok);
    CHECK(r.dx_px == Approx(-4).margin(0.1));
    CHECK(r.dy_px == Approx(3).margin(0.1));
  }
  RegistrationOptions bad = with(RegistrationMethod::Phase);
  bad.roi = cv::Rect(400, 400, 200, 200);
  CHECK_THROWS_WITH(register_images(ref, cur, bad), Catch::Contains("outside"));
}

TEST_CASE(
    "consensus accepts agreeing translations, and on a rotated pair compares log-polar with ORB",
    "[unit]") {
  std::mt19937 rng(3);
  const cv::Mat render = semservo::testing::render_gold_on_carbon(760, 88);
  const cv::Mat ref =
      semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 20, 1, 1, rng);
  const cv::Mat moved = semservo::testing::degrade(
      semservo::testing::crop_centre(semservo::testing::fourier_shift(render, 1.6, -0.4), 512), 18,
      1, 1, rng);
  Registration r = register_images(ref, moved, with(RegistrationMethod::Consensus));
  REQUIRE(r.ok);
  CHECK(r.dx_px == Approx(1.6).margin(0.05));
  CHECK(r.dy_px == Approx(-0.4).margin(0.05));
  CHECK(r.note.empty());
  cv::Matx23d truth;
  const cv::Mat rotated = semservo::testing::degrade(
      semservo::testing::rotate_translate_crop(render, 512, 4.0, 0.5, 0.5, &truth), 18, 1, 1, rng);
  r = register_images(ref, rotated, with(RegistrationMethod::Consensus));
  INFO(r.reason << r.note);
  REQUIRE(r.ok);
  CHECK(r.rotation_deg == Approx(4.0).margin(0.05));
  CHECK(std::hypot(r.dx_px - 0.5, r.dy_px - 0.5) <= 0.05);
  CHECK_THAT(r.note, Catch::Contains("log-polar and orb"));
  // Two rotation-capable methods that disagree are refused, with both answers.
  RegistrationOptions strict = with(RegistrationMethod::Consensus);
  strict.consensus.max_rotation_disagreement_deg = 0;
  r = register_images(ref, rotated, strict);
  CHECK_FALSE(r.ok);
  CHECK_THAT(r.reason, Catch::Contains("disagree"));
  CHECK(r.dx_px == 0);
}

TEST_CASE("the default does not trust phase correlation on a rotated or scaled pair", "[unit]") {
  // Phase correlation alone finds a confident peak at a translation 0.2-2.4 px off on these.
  std::mt19937 rng(41);
  std::uniform_real_distribution<double> t(-8, 8);
  int i = 0;
  for (double a : {-3.0, -0.8, 0.5, 1.5, 4.0}) {
    const cv::Mat render = semservo::testing::render_gold_on_carbon(760, 500 + i++);
    const double tx = t(rng), ty = t(rng);
    const cv::Mat ref =
        semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 18, 1, 1, rng);
    const cv::Mat cur = semservo::testing::degrade(
        semservo::testing::rotate_translate_crop(render, 512, a, tx, ty, nullptr), 17, 1.1, 0.9,
        rng);
    const Registration r = register_images(ref, cur);  // default options
    INFO("angle " << a << " got " << r.dx_px << ", " << r.dy_px << ", " << r.rotation_deg
                  << " deg: " << r.reason << r.note);
    REQUIRE(r.ok);
    CHECK(r.method == "logpolar");
    CHECK_THAT(r.note, Catch::Contains("rotation") && Catch::Contains("seen by"));
    CHECK(std::abs(r.rotation_deg - a) <= 0.05);
    CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) <= 0.05);
    // Asked to refuse instead, it names the angle it saw.
    RegistrationOptions refuse;
    refuse.rotation_guard.use_log_polar = false;
    const Registration q = register_images(ref, cur, refuse);
    CHECK_FALSE(q.ok);
    const auto at = q.reason.find("rotation ");
    REQUIRE(at != std::string::npos);
    CHECK(std::stod(q.reason.substr(at + 9)) == Approx(a).margin(0.1));
    CHECK(q.dx_px == 0);
  }
  // A 1.5% scale change (magnification) is caught the same way.
  const cv::Mat render = semservo::testing::render_gold_on_carbon(760, 510);
  const cv::Mat ref =
      semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 18, 1, 1, rng);
  cv::Mat A = cv::getRotationMatrix2D(cv::Point2f(379.5f, 379.5f), 0.0, 1.015);
  cv::Mat zoomed;
  cv::warpAffine(render, zoomed, A, render.size(), cv::INTER_LANCZOS4, cv::BORDER_REFLECT);
  const cv::Mat cur =
      semservo::testing::degrade(semservo::testing::crop_centre(zoomed, 512), 18, 1, 1, rng);
  const Registration r = register_images(ref, cur);
  INFO(r.reason << r.note);
  REQUIRE(r.ok);
  CHECK(r.method == "logpolar");
  CHECK(r.scale == Approx(1.015).margin(0.001));
}

TEST_CASE(
    "the rotation guard's limit is where phase correlation's translation error reaches 0.1 px",
    "[unit]") {
  // Below the limit the guard lets phase correlation answer, and its translation is within
  // 0.1 px; pure translations never trip it.
  const RotationGuardOptions g;
  std::mt19937 rng(17);
  std::uniform_real_distribution<double> t(-8, 8);
  double worst_below = 0;
  int i = 0;
  for (double a : {-g.max_rotation_deg, 0.0, 0.5 * g.max_rotation_deg, g.max_rotation_deg}) {
    for (int rep = 0; rep < 3; ++rep) {
      const cv::Mat render = semservo::testing::render_gold_on_carbon(700, 900 + i++);
      const double tx = t(rng), ty = t(rng);
      const cv::Mat ref =
          semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 16, 1, 1, rng);
      const cv::Mat cur = semservo::testing::degrade(
          semservo::testing::rotate_translate_crop(render, 512, a, tx, ty, nullptr), 15, 1.12, 0.88,
          rng);
      const Registration r = register_images(ref, cur);
      INFO("angle " << a << ": " << r.reason << r.note);
      REQUIRE(r.ok);
      if (a == 0) CHECK(r.method == "phase");
      worst_below = std::max(worst_below, std::hypot(r.dx_px - tx, r.dy_px - ty));
    }
  }
  INFO("worst translation error at or below the limit " << worst_below << " px");
  CHECK(worst_below < 0.1);
  // At three times the limit phase correlation alone is 0.15 px off at worst; the guard hands
  // those pairs to log-polar.
  for (int rep = 0; rep < 3; ++rep) {
    const double a = (rep % 2 ? -3 : 3) * g.max_rotation_deg;
    const cv::Mat render = semservo::testing::render_gold_on_carbon(700, 950 + rep);
    const double tx = t(rng), ty = t(rng);
    const cv::Mat ref =
        semservo::testing::degrade(semservo::testing::crop_centre(render, 512), 16, 1, 1, rng);
    const cv::Mat cur = semservo::testing::degrade(
        semservo::testing::rotate_translate_crop(render, 512, a, tx, ty, nullptr), 15, 1.12, 0.88,
        rng);
    const Registration r = register_images(ref, cur);
    INFO("angle " << a << ": " << r.reason << r.note);
    REQUIRE(r.ok);
    CHECK(r.method == "logpolar");
    CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) < 0.05);
  }
}

TEST_CASE("the engine is reusable per frame and matches the one-shot result", "[unit]") {
  const auto s = make_drift_sequence(256, 4, 5.0, 18.0, 18.0, 31);
  PhaseCorrelator pc;
  pc.set_reference(s.frames[0]);
  for (size_t k = 1; k < s.frames.size(); ++k) {
    const Registration a = pc.estimate(s.frames[k]);
    const Registration b = register_images(s.frames[0], s.frames[k]);
    REQUIRE(a.ok);
    CHECK(a.dx_px == Approx(b.dx_px).margin(1e-6));
    CHECK(a.dy_px == Approx(b.dy_px).margin(1e-6));
  }
  Registrar unset;
  CHECK_THROWS_AS(unset.register_frame(s.frames[1]), std::logic_error);
  CHECK_THROWS_AS(register_images(s.frames[0], cv::Mat()), std::invalid_argument);
  CHECK_THROWS_WITH(register_images(s.frames[0], cv::Mat(100, 100, CV_8U, cv::Scalar(1))),
                    Catch::Contains("differ in size"));
}

TEST_CASE("engines on different threads plan and run concurrently", "[unit]") {
  const auto s = make_drift_sequence(192, 2, 4.0, 20.0, 20.0, 8);
  std::vector<std::thread> threads;
  std::vector<double> err(4, 1e9);
  for (int t = 0; t < 4; ++t) {
    threads.emplace_back([&, t] {
      // Sizes differ per thread, so plans are created concurrently (guarded inside).
      const cv::Rect roi(0, 0, 160 - 8 * t, 150 + 6 * t);
      PhaseCorrelator pc;
      const Registration r = pc.estimate(s.frames[0], s.frames[1], roi);
      if (r.ok)
        err[static_cast<size_t>(t)] = std::hypot(r.dx_px - s.truth[1].x, r.dy_px - s.truth[1].y);
    });
  }
  for (auto& th : threads) th.join();
  for (double e : err) CHECK(e < 0.1);
}

TEST_CASE("Artimagen drift set: phase RMS <= 0.05 px, keypoints <= 0.2 px", "[unit][artimagen]") {
  const auto dir = artimagen_dir() / "drift";
  if (!std::filesystem::exists(dir / "truth.csv")) {
    WARN("Artimagen set not found at " << dir << "; skipped");
    return;
  }
  const auto rows = semservo::io::read_csv(dir / "truth.csv").rows;
  const cv::Mat ref = cv::imread((dir / "frame_00.png").string(), cv::IMREAD_UNCHANGED);
  REQUIRE_FALSE(ref.empty());
  for (auto m :
       {RegistrationMethod::Phase, RegistrationMethod::Orb, RegistrationMethod::Consensus}) {
    Registrar reg(with(m));
    reg.set_reference(ref);
    double se = 0;
    for (size_t k = 1; k < rows.size(); ++k) {
      char name[32];
      std::snprintf(name, sizeof name, "frame_%02zu.png", k);
      const Registration r =
          reg.register_frame(cv::imread((dir / name).string(), cv::IMREAD_UNCHANGED));
      REQUIRE(r.ok);
      CHECK(r.note.empty());  // a pure translation: the rotation guard stays quiet
      se += std::pow(r.dx_px - std::stod(rows[k][1]), 2) +
            std::pow(r.dy_px - std::stod(rows[k][2]), 2);
    }
    const double rms = std::sqrt(se / (rows.size() - 1));
    INFO(registration_method_name(m) << " RMS " << rms);
    CHECK(rms <= (m == RegistrationMethod::Orb ? 0.2 : 0.05));
  }
}

TEST_CASE("Artimagen rotation set: rotation within 0.05 deg, translation within 0.05 px",
          "[unit][artimagen]") {
  const auto dir = artimagen_dir() / "rotation";
  if (!std::filesystem::exists(dir / "truth.csv")) {
    WARN("Artimagen set not found at " << dir << "; skipped");
    return;
  }
  for (const auto& row : semservo::io::read_csv(dir / "truth.csv").rows) {
    const cv::Mat ref = cv::imread((dir / row[1]).string(), cv::IMREAD_UNCHANGED);
    const cv::Mat cur = cv::imread((dir / row[2]).string(), cv::IMREAD_UNCHANGED);
    const double angle = std::stod(row[3]), tx = std::stod(row[4]), ty = std::stod(row[5]);
    // Phase (the default) detects the rotation and hands the pair to log-polar; consensus
    // compares log-polar with ORB instead of refusing.
    for (auto m : {RegistrationMethod::LogPolar, RegistrationMethod::Orb, RegistrationMethod::Phase,
                   RegistrationMethod::Consensus}) {
      INFO(row[1] << " " << registration_method_name(m));
      const Registration r = register_images(ref, cur, with(m));
      INFO(r.reason << r.note);
      REQUIRE(r.ok);
      CHECK(std::abs(r.rotation_deg - angle) <= 0.05);
      // Log-polar's refinement (the guard hands these pairs to it) is held to 0.005 deg.
      if (m != RegistrationMethod::Orb) CHECK(std::abs(r.rotation_deg - angle) <= 0.005);
      CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) <= (m == RegistrationMethod::Orb ? 0.2 : 0.05));
      // H is Artimagen's a11..a23 matrix: compare where both send the image corners.
      const cv::Matx33d T(std::stod(row[8]), std::stod(row[9]), std::stod(row[10]),
                          std::stod(row[11]), std::stod(row[12]), std::stod(row[13]), 0, 0, 1);
      for (const cv::Vec3d& p : {cv::Vec3d(0, 0, 1), cv::Vec3d(511, 0, 1), cv::Vec3d(0, 511, 1),
                                 cv::Vec3d(511, 511, 1)}) {
        const cv::Vec3d a = r.H * p, b = T * p;
        CHECK(std::hypot(a[0] / a[2] - b[0], a[1] / a[2] - b[1]) <= 0.25);
      }
    }
    // The thesis' full homography: tracked on the reference grid (the current image mapped back by
    // the RANSAC model first), its correspondences carry no rotation error. Fitted on the corners'
    // own positions it was 0.049 deg and 0.21 px off at worst on this set.
    RegistrationOptions h = with(RegistrationMethod::Orb);
    h.keypoints.model = "homography";
    INFO(row[1] << " orb homography");
    const Registration r = register_images(ref, cur, h);
    REQUIRE(r.ok);
    CHECK(std::abs(r.rotation_deg - angle) <= 0.02);
    CHECK(std::hypot(r.dx_px - tx, r.dy_px - ty) <= 0.05);
  }
}

// Measurement behind RotationGuardOptions (not a check; run with the tag "[measure]"): phase
// correlation's translation error against the rotation (or scale change) of the pair, and the
// guard's estimate of it, on 12 gold-on-carbon pairs per row, reference 18 dB, current at the SNR
// given, translations within +-8 px; then the guard on the Artimagen drift frames (pure
// translation). The guard's estimate is read from its refusal with every limit below zero.
TEST_CASE("rotation guard measurement", "[.][measure]") {
  RegistrationOptions phase_only;
  phase_only.rotation_guard.enabled = false;
  RegistrationOptions probe;
  probe.rotation_guard.max_rotation_deg = -1;
  probe.rotation_guard.use_log_polar = false;
  struct Guess {
    double rotation_deg = 99, scale = 99;
    bool spectrum = false;
  };
  auto guess = [&](const cv::Mat& ref, const cv::Mat& cur) {
    const Registration r = register_images(ref, cur, probe);
    Guess g;
    const auto at = r.reason.find("rotation ");
    const auto sc = r.reason.find("scale ");
    if (r.ok || at == std::string::npos || sc == std::string::npos) return g;
    g.rotation_deg = std::stod(r.reason.substr(at + 9));
    g.scale = std::stod(r.reason.substr(sc + 6));
    g.spectrum = r.reason.find("log-polar spectrum") != std::string::npos;
    return g;
  };
  std::printf(
      "| size (px) | rotation (deg) | scale | current SNR (dB) | phase error RMS (px) | phase "
      "error max (px) | "
      "guard rotation error max (deg) | guard scale error max | pairs the quadrants could not "
      "judge |\n"
      "|---|---|---|---|---|---|---|---|---|\n");
  struct Row {
    int size;
    double angle, scale, snr;
  };
  std::vector<Row> rows;
  for (int size : {512, 256}) {
    for (double a : {0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 4.0})
      rows.push_back({size, a, 1.0, 15});
    for (double snr : {10.0, 5.0, 3.0}) rows.push_back({size, 0.0, 1.0, snr});
    for (double sc : {1.001, 1.002, 1.0035, 1.005}) rows.push_back({size, 0.0, sc, 15});
  }
  for (const Row& row : rows) {
    std::mt19937 rng(1000);
    std::uniform_real_distribution<double> t(-8, 8);
    double se = 0, emax = 0, rmax = 0, smax = 0;
    int spectrum = 0;
    const int n = 12;
    for (int k = 0; k < n; ++k) {
      const int big = row.size + 190;
      const cv::Mat render = semservo::testing::render_gold_on_carbon(big, 2000 + k);
      const double tx = t(rng), ty = t(rng), sign = k % 2 ? -1 : 1;
      const double angle = sign * row.angle, scale = k % 2 ? 1 / row.scale : row.scale;
      const cv::Mat ref = semservo::testing::degrade(
          semservo::testing::crop_centre(render, row.size), 18, 1, 1, rng);
      cv::Mat A =
          cv::getRotationMatrix2D(cv::Point2f((big - 1) / 2.0f, (big - 1) / 2.0f), angle, scale);
      A.at<double>(0, 2) += tx;
      A.at<double>(1, 2) += ty;
      cv::Mat moved;
      cv::warpAffine(render, moved, A, render.size(), cv::INTER_LANCZOS4, cv::BORDER_REFLECT);
      const cv::Mat cur = semservo::testing::degrade(
          semservo::testing::crop_centre(moved, row.size), row.snr, 1.12, 0.88, rng);
      const Registration p = register_images(ref, cur, phase_only);
      const double e = p.ok ? std::hypot(p.dx_px - tx, p.dy_px - ty) : 99;
      se += e * e;
      emax = std::max(emax, e);
      const Guess g = guess(ref, cur);
      rmax = std::max(rmax, std::abs(g.rotation_deg - angle));
      smax = std::max(smax, std::abs(g.scale - scale));
      spectrum += g.spectrum ? 1 : 0;
    }
    std::printf("| %d | %.2f | %.4f | %.0f | %.3f | %.3f | %.3f | %.5f | %d |\n", row.size,
                row.angle, row.scale, row.snr, std::sqrt(se / n), emax, rmax, smax, spectrum);
  }
  const auto dir = artimagen_dir() / "drift";
  if (!std::filesystem::exists(dir)) return;
  const cv::Mat ref = cv::imread((dir / "frame_00.png").string(), cv::IMREAD_UNCHANGED);
  double rmax = 0, smax = 0;
  for (int k = 1; k < 10; ++k) {
    char name[32];
    std::snprintf(name, sizeof name, "frame_%02d.png", k);
    const Guess g = guess(ref, cv::imread((dir / name).string(), cv::IMREAD_UNCHANGED));
    rmax = std::max(rmax, std::abs(g.rotation_deg));
    smax = std::max(smax, std::abs(g.scale - 1));
  }
  std::printf(
      "Artimagen drift frames 1-9 (no rotation): guard |rotation| max %.4f deg, |scale - 1| max "
      "%.5f\n",
      rmax, smax);
}
