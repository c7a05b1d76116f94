#include <catch2/catch.hpp>

#include <filesystem>

#include <opencv2/imgcodecs.hpp>

#include "semservo/io/image_file.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {
fs::path tmp(const std::string& name) {
  auto d = fs::temp_directory_path() / ("semservo_io_" + std::to_string(::getpid()));
  fs::create_directories(d);
  return d / name;
}

core::Frame make_frame(int bits) {
  core::Frame f;
  f.header.sequence = 1234;
  f.header.scan_start_ns = 1'000'000'000;
  f.header.scan_end_ns = 1'026'000'000;
  f.header.width = 64;
  f.header.height = 48;
  f.header.bit_depth = bits;
  f.header.pixel_size_nm = 41.46;
  f.header.dwell_ns = 100;
  f.header.magnification = 5000;
  f.header.wd_mm = 10.5;
  f.header.focus_step = 2051;
  f.header.scan_rotation_deg = -12.5;
  f.header.stage = {1.5, -2.25, 0.125};
  f.header.settings_generation = 7;
  f.header.brightness = 41;
  f.header.stigmator_y = -8.5;
  f.header.aperture_um = 70;
  f.header.raster_width = 128;
  f.header.scan_x = 16;
  f.header.scan_w = 64;
  f.header.scan_step = 2;
  f.header.beam_shift_x_um = 1.25;
  f.image = cv::Mat(48, 64, bits == 8 ? CV_8UC1 : CV_16UC1);
  cv::randu(f.image, 0, bits == 8 ? 256 : 65536);
  return f;
}
}  // namespace

TEST_CASE("a frame TIFF keeps pixels, pixel size and the whole header", "[unit][io]") {
  for (int bits : {8, 16}) {
    const auto f = make_frame(bits);
    const auto p = tmp("frame" + std::to_string(bits) + ".tiff").string();
    REQUIRE_FALSE(io::write_frame_tiff(p, f));
    auto info = io::read_tiff_info(p);
    REQUIRE(info.ok());
    CHECK(info->width == 64);
    CHECK(info->height == 48);
    CHECK(info->bits == bits);
    // Resolution is stored as a float in pixels per micron.
    CHECK(info->pixel_size_nm == Approx(41.46).epsilon(1e-6));
    CHECK(info->description.rfind("ImageJ=", 0) == 0);
    CHECK_THAT(info->description, Catch::Contains("unit=micron"));
    auto back = io::read_frame_tiff(p);
    REQUIRE(back.ok());
    const auto& h = (*back)->header;
    CHECK(h.sequence == 1234);
    CHECK(h.scan_end_ns == 1'026'000'000);
    CHECK(h.focus_step == 2051);
    CHECK(h.scan_rotation_deg == -12.5);
    CHECK(h.stage.y_um == -2.25);
    CHECK(h.settings_generation == 7);
    CHECK(h.pixel_size_nm == 41.46);
    CHECK(h.brightness == 41);
    CHECK(h.stigmator_y == -8.5);
    CHECK(h.aperture_um == 70);
    CHECK(h.raster_width == 128);
    CHECK(h.scan_x == 16);
    CHECK(h.scan_w == 64);
    CHECK(h.scan_step == 2);
    CHECK(h.beam_shift_x_um == 1.25);
    CHECK(cv::norm((*back)->image, f.image, cv::NORM_INF) == 0);
  }
}

TEST_CASE("8-bit frames written at 16 bit use the full range, and back", "[unit][io]") {
  auto f = make_frame(8);
  const auto p16 = tmp("up.tiff").string();
  REQUIRE_FALSE(io::write_frame_tiff(p16, f, 16));
  auto m = io::read_image(p16);
  REQUIRE(m.ok());
  REQUIRE(m->type() == CV_16UC1);
  CHECK(m->at<std::uint16_t>(3, 5) == f.image.at<std::uint8_t>(3, 5) * 257);
  core::Frame g;
  g.header = f.header;
  g.header.bit_depth = 16;
  g.image = *m;
  const auto p8 = tmp("down.tiff").string();
  REQUIRE_FALSE(io::write_frame_tiff(p8, g, 8));
  auto m8 = io::read_image(p8);
  REQUIRE(m8.ok());
  CHECK(cv::norm(*m8, f.image, cv::NORM_INF) == 0);
  CHECK(io::write_frame_tiff(p8, g, 12));
}

TEST_CASE("float TIFFs round-trip with their metadata", "[unit][io]") {
  cv::Mat d(20, 30, CV_32FC1);
  cv::randn(d, 0.0, 100.0);
  const auto p = tmp("depth.tiff").string();
  REQUIRE_FALSE(io::write_float_tiff(p, d, 12.5, {{"unit", "nm"}}));
  auto m = io::read_image(p);
  REQUIRE(m.ok());
  REQUIRE(m->type() == CV_32FC1);
  CHECK(cv::norm(*m, d, cv::NORM_INF) == 0);
  auto info = io::read_tiff_info(p);
  REQUIRE(info.ok());
  CHECK(info->is_float);
  CHECK(info->metadata["unit"] == "nm");
  CHECK(info->pixel_size_nm == Approx(12.5).epsilon(1e-6));
  CHECK(io::write_float_tiff(p, cv::Mat(3, 3, CV_8UC1)));
}

TEST_CASE("PNG files read at their own depth, colour becomes grey", "[unit][io]") {
  cv::Mat g16(10, 12, CV_16UC1, cv::Scalar(40000));
  const auto p16 = tmp("g16.png").string();
  REQUIRE(cv::imwrite(p16, g16));
  auto m = io::read_image(p16);
  REQUIRE(m.ok());
  CHECK(m->type() == CV_16UC1);
  CHECK(m->at<std::uint16_t>(0, 0) == 40000);
  cv::Mat rgb(10, 12, CV_8UC3, cv::Scalar(100, 100, 100));
  const auto pc = tmp("rgb.png").string();
  REQUIRE(cv::imwrite(pc, rgb));
  auto c = io::read_image(pc);
  REQUIRE(c.ok());
  CHECK(c->type() == CV_8UC1);
  CHECK(c->at<std::uint8_t>(0, 0) == 100);
}

TEST_CASE("unreadable files give errors naming the file", "[unit][io]") {
  auto r = io::read_image("/nonexistent/x.tiff");
  REQUIRE_FALSE(r.ok());
  CHECK(r.error().code == core::make_error_code(core::Errc::not_found));
  CHECK_THAT(r.error().message(), Catch::Contains("/nonexistent/x.tiff"));
  const auto p = tmp("junk.png").string();
  {
    std::FILE* f = std::fopen(p.c_str(), "w");
    std::fputs("not an image", f);
    std::fclose(f);
  }
  auto j = io::read_image(p);
  REQUIRE_FALSE(j.ok());
  CHECK_THAT(j.error().message(), Catch::Contains("junk.png"));
  CHECK(io::write_frame_tiff("/nonexistent/dir/f.tiff", make_frame(8)));
}
