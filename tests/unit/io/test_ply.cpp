#include <catch2/catch.hpp>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "semservo/io/ply.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

std::string slurp(const fs::path& p) {
  std::ifstream in(p);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

fs::path tmp_ply(const std::string& name) {
  auto d = fs::temp_directory_path() / ("semservo_ply_" + std::to_string(::getpid()));
  fs::create_directories(d);
  return d / name;
}

}  // namespace

TEST_CASE("a height map is written as a PLY mesh in um", "[unit][io]") {
  cv::Mat h = (cv::Mat_<float>(2, 2) << 1.0f, 2.0f, 3.0f, 4.5f);
  cv::Mat t = (cv::Mat_<std::uint8_t>(2, 2) << 10, 20, 30, 40);
  const auto p = tmp_ply("mesh.ply");
  REQUIRE_FALSE(io::write_height_ply(p.string(), h, t, {0.5, true, true}));
  CHECK(slurp(p) ==
        "ply\nformat ascii 1.0\ncomment semservo shape from focus; x y in um, z in um\n"
        "element vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0.000 -0.000 1.000 10 10 10\n0.500 -0.000 2.000 20 20 20\n"
        "0.000 -0.500 3.000 30 30 30\n0.500 -0.500 4.500 40 40 40\n"
        "3 0 2 1\n3 1 2 3\n");
}

TEST_CASE("a PLY point cloud skips pixels without a height", "[unit][io]") {
  cv::Mat h = (cv::Mat_<float>(2, 2) << 1.0f, NAN, 3.0f, 4.0f);
  cv::Mat t(2, 2, CV_8U, cv::Scalar(7));
  const auto p = tmp_ply("cloud.ply");
  REQUIRE_FALSE(io::write_height_ply(p.string(), h, t, {}));
  const auto s = slurp(p);
  CHECK(s.find("x y in px") != std::string::npos);
  CHECK(s.find("element vertex 3\n") != std::string::npos);
  CHECK(s.find("element face") == std::string::npos);
  CHECK(s.substr(s.find("end_header\n")) ==
        "end_header\n0.000 0.000 1.000 7 7 7\n0.000 1.000 3.000 7 7 7\n1.000 1.000 4.000 7 7 7\n");
  // With a mesh, only the triangle whose corners all have a height remains.
  cv::Mat corner = (cv::Mat_<float>(2, 2) << 1.0f, 2.0f, 3.0f, NAN);
  REQUIRE_FALSE(io::write_height_ply(p.string(), corner, t, {.mesh = true}));
  CHECK(slurp(p).find("element face 1\n") != std::string::npos);
}

TEST_CASE("a PLY that cannot be written names the path", "[unit][io]") {
  cv::Mat h(2, 2, CV_32F, cv::Scalar(1)), t(2, 2, CV_8U, cv::Scalar(0));
  auto st = io::write_height_ply("/nonexistent-dir/x.ply", h, t, {});
  REQUIRE(st);
  CHECK(st.message().find("cannot write /nonexistent-dir/x.ply") == 0);
  CHECK(io::write_height_ply("/tmp/x.ply", h, cv::Mat(3, 3, CV_8U), {}));
}
