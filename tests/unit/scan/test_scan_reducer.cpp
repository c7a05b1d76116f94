// Waveform -> ideal detector -> reducer: the image is the detector's picture of the field at the
// pixel centres, exactly, whatever the scan does on the way (settle samples, oversampling, line
// and frame repeats, serpentine, several blocks, rotation, shift); and the volts -> grey map.
#include <catch2/catch.hpp>
#include <cmath>

#include "scan_rig.hpp"

using namespace semservo::scan;
using namespace semservo::scan::test;

namespace {

constexpr double kAiMin = -2, kAiMax = 3;

/// A chessboard of 8 x 8 raster positions, each cell its own grey (full scale `full`): a
/// function of the field position only. Pixel centres sit half a position from any cell edge.
struct Cells {
  ScanArea raster;
  int full = 255;
  int grey(double u, double v) const {
    const int cx = static_cast<int>(std::floor((u + 1) * raster.width / 2 / 8));
    const int cy = static_cast<int>(std::floor((v + 1) * raster.height / 2 / 8));
    const int g = ((cx + 40) * 37 + (cy + 40) * 11) % (full + 1);
    return full == 255 ? g : (g * 97) % (full + 1);
  }
  float volts(int grey) const {
    return static_cast<float>(kAiMin + (kAiMax - kAiMin) * grey / static_cast<double>(full));
  }
};

/// The image the reducer must give: each pixel the cell its centre falls in.
cv::Mat expected_image(const ScanPlan& p, const Cells& cells) {
  const bool deep = p.settings().bit_depth == 16;
  cv::Mat e(p.out_height(), p.out_width(), deep ? CV_16UC1 : CV_8UC1);
  for (int l = 0; l < p.out_height(); ++l)
    for (int c = 0; c < p.out_width(); ++c) {
      const auto f = expected_field(p.settings(), c, l);
      const int g = cells.grey(f[0], f[1]);
      if (deep)
        e.at<std::uint16_t>(l, c) = static_cast<std::uint16_t>(g);
      else
        e.at<std::uint8_t>(l, c) = static_cast<std::uint8_t>(g);
    }
  return e;
}

bool same(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::countNonZero(a != b) == 0;
}

ScanPlan plan(const ScanSettings& s, std::size_t block) {
  auto p = ScanPlan::make(s, FieldVolts{0.25, -0.5, 4, -3}, kWide, fast_daq(block));
  INFO((p.ok() ? std::string() : p.error().message()));
  REQUIRE(p.ok());
  return *p;
}

}  // namespace

TEST_CASE("round trip: waveform -> ideal detector -> reducer reproduces the image exactly",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {256, 192, 16, 8, 0, 0, 2, 3};
  s.dwell_ns = 100;
  s.settle_ns = 450;  // 5 samples the detector fills with garbage
  s.frame_settle_ns = 2000;
  std::size_t block = 1u << 22;
  SECTION("plain") {}
  SECTION("oversampled, repeated, in several blocks") {
    s.oversampling = 4, s.line_repeat = 2, s.frame_repeat = 3;
    block = 2000;
  }
  SECTION("serpentine, reduced back left to right") {
    s.serpentine = true, s.line_repeat = 3;
    block = 5000;
  }
  SECTION("rotated a quarter turn and shifted by whole cells") {
    s.rotation_deg = 90, s.shift = {0.125, -0.25}, s.oversampling = 3;
  }
  SECTION("rotated a half turn, 16-bit") { s.rotation_deg = 180, s.bit_depth = 16; }
  SECTION("serpentine with a run-up settle") {
    s.serpentine = true, s.settle_run_up = true, s.oversampling = 2;
  }
  const ScanPlan p = plan(s, block);
  Cells cells{s.area, s.bit_depth == 16 ? 65535 : 255};
  const auto det = [&](const DetectorSample& d) {
    return d.settle ? 1e4f : cells.volts(cells.grey(d.u, d.v));
  };
  const cv::Mat img = scan_frame(p, det, kAiMin, kAiMax);
  const cv::Mat want = expected_image(p, cells);
  CHECK(img.rows == p.out_height());
  CHECK(img.cols == p.out_width());
  double lo = 0, hi = 0;
  cv::minMaxLoc(want, &lo, &hi);
  CHECK(hi - lo > 0.5 * cells.full);  // the picture is not flat
  CHECK(same(img, want));
}

TEST_CASE("oversampled values, line repeats and frame repeats are averaged", "[unit][scan]") {
  ScanSettings s;
  s.area = {64, 64, 0, 0, 0, 0, 1, 1};
  s.dwell_ns = 100;
  s.settle_ns = 200;
  s.oversampling = 4, s.line_repeat = 2, s.frame_repeat = 2;
  s.serpentine = true;
  const ScanPlan p = plan(s, 1000);
  REQUIRE(p.blocks() > 1);
  Cells cells{s.area};
  // Known offsets in grey levels: the means over sub-samples (1), repeats (3) and passes (2).
  const int sub[4] = {0, 0, 0, 4}, rep[2] = {0, 6}, pass[2] = {-1, 5};
  const auto det = [&](const DetectorSample& d) {
    if (d.settle) return -1e4f;
    const int g = std::clamp(cells.grey(d.u, d.v), 0, 200);
    return cells.volts(g + sub[d.sub] + rep[d.repeat] + pass[d.pass]);
  };
  const cv::Mat img = scan_frame(p, det, kAiMin, kAiMax);
  cv::Mat want = expected_image(p, cells);
  want = cv::min(want, 200) + 6;
  CHECK(same(img, want));
}

TEST_CASE("volts become grey through the detector offset and gain, 8 or 16 bit", "[unit][scan]") {
  ScanSettings s;
  s.area = {8, 8, 0, 0, 0, 0, 1, 1};
  const auto grey = [&](float v, int bits, double gain, double offset) {
    s.bit_depth = bits, s.gain = gain, s.offset = offset;
    const ScanPlan p = plan(s, 1u << 20);
    const cv::Mat m = scan_frame(
        p, [v](const DetectorSample&) { return v; }, -1, 1);
    cv::Mat as32;
    m.convertTo(as32, CV_32S);
    CHECK(cv::countNonZero(as32 != as32.at<int>(0, 0)) == 0);
    return as32.at<int>(0, 0);
  };
  // ((v - min) / range - 0.5) gain + 0.5 + offset, clamped to 0..1, times full scale.
  CHECK(grey(0.25f, 8, 1, 0) == 159);       // 0.625 x 255 = 159.4
  CHECK(grey(0.25f, 8, 2, 0.1) == 217);     // 0.85 x 255 = 216.75
  CHECK(grey(0.25f, 16, 2, 0.1) == 55705);  // 0.85 x 65535 = 55704.75
  CHECK(grey(0.25f, 8, 2, 0) == 191);       // 0.75 x 255 = 191.25
  CHECK(grey(1.0f, 8, 2, 0) == 255);        // 1.5 clamps to full scale
  CHECK(grey(-0.9f, 16, 3, -0.2) == 0);     // below 0 clamps to black
  CHECK(grey(-1.0f, 8, 1, 0) == 0);
  CHECK(grey(1.0f, 16, 1, 0) == 65535);
}

TEST_CASE("the reducer streams: lines done block by block, partial frames, wrong input refused",
          "[unit][scan]") {
  ScanSettings s;
  s.area = {64, 64, 0, 0, 0, 0, 1, 1};
  s.dwell_ns = 100, s.frame_repeat = 2, s.oversampling = 2;
  const ScanPlan p = plan(s, 64 * 10);
  REQUIRE(p.lines_per_block() == 10);
  REQUIRE(p.blocks() == 7);
  PixelReducer r(p, 0, 1);
  const auto block = [&](int b, float v) {
    return std::vector<float>(p.block_ao_samples(b) * 2, v);
  };
  for (int b = 0; b < p.blocks(); ++b) {
    r.accumulate(0, b, block(b, 0.2f));
    CHECK(r.lines_done() == 0);  // every line waits for its second pass
  }
  r.accumulate(1, 0, block(0, 0.5f));
  CHECK(r.lines_done() == 10);
  r.accumulate(1, 1, block(1, 0.5f));
  CHECK(r.lines_done() == 20);
  const cv::Mat partial = r.finish();
  CHECK(partial.at<std::uint8_t>(0, 0) == 89);   // (0.2 + 0.5) / 2 x 255 = 89.25
  CHECK(partial.at<std::uint8_t>(25, 3) == 51);  // one pass so far: 0.2 x 255
  for (int b = 2; b < p.blocks(); ++b) r.accumulate(1, b, block(b, 0.5f));
  CHECK(r.lines_done() == 64);
  CHECK(cv::countNonZero(r.finish() != 89) == 0);

  CHECK_THROWS_AS(r.accumulate(1, 0, block(0, 0)), std::invalid_argument);  // pass twice
  CHECK_THROWS_AS(r.accumulate(2, 0, block(0, 0)), std::invalid_argument);  // no third pass
  r.begin_frame();
  CHECK(r.lines_done() == 0);
  CHECK(cv::countNonZero(r.finish()) == 0);  // nothing scanned yet: black
  CHECK_THROWS_AS(r.accumulate(1, 0, block(0, 0)), std::invalid_argument);  // pass 0 first
  CHECK_THROWS_AS(r.accumulate(0, 7, block(6, 0)), std::invalid_argument);
  CHECK_THROWS_AS(r.accumulate(0, 0, std::vector<float>(10)), std::invalid_argument);
  CHECK_THROWS_AS(PixelReducer(p, 1, 1), std::invalid_argument);
  CHECK_THROWS_AS(PixelReducer(p, 0, NAN), std::invalid_argument);
}
