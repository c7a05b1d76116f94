#include "semservo/io/ply.hpp"

#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#include <fmt/format.h>

namespace semservo::io {

namespace {

/// Vertex number of each pixel (-1: non-finite height, no vertex).
std::vector<int> vertex_index(const cv::Mat& height_um, int& count) {
  std::vector<int> index(height_um.total(), -1);
  count = 0;
  for (int r = 0; r < height_um.rows; ++r)
    for (int c = 0; c < height_um.cols; ++c)
      if (std::isfinite(height_um.at<float>(r, c))) index[r * height_um.cols + c] = count++;
  return index;
}

/// Calls `emit(a, b, c)` for the two triangles of each pixel square whose corners all exist.
template <typename Emit>
void for_each_face(const std::vector<int>& index, int w, int h, Emit&& emit) {
  for (int y = 0; y + 1 < h; ++y)
    for (int x = 0; x + 1 < w; ++x) {
      const int a = index[y * w + x], b = index[y * w + x + 1], c = index[(y + 1) * w + x],
                d = index[(y + 1) * w + x + 1];
      if (a >= 0 && b >= 0 && c >= 0) emit(a, c, b);
      if (b >= 0 && c >= 0 && d >= 0) emit(b, c, d);
    }
}

core::Error write_error(const std::string& path, int err) {
  return core::Error(
      core::Errc::unavailable,
      fmt::format("cannot write {}: {}", path, err != 0 ? std::strerror(err) : "write failed"));
}

}  // namespace

core::Status write_height_ply(const std::string& path, const cv::Mat& height_um,
                              const cv::Mat& texture, const PlyOptions& o) {
  if (height_um.type() != CV_32FC1 || texture.type() != CV_8UC1 ||
      texture.size() != height_um.size()) {
    return core::Error(core::Errc::invalid_argument,
                       fmt::format("cannot write {}: the height map must be CV_32F and the texture "
                                   "CV_8U of the same size",
                                   path));
  }
  int vertices = 0;
  const auto index = vertex_index(height_um, vertices);
  const int w = height_um.cols, h = height_um.rows;
  int faces = 0;
  if (o.mesh) for_each_face(index, w, h, [&](int, int, int) { ++faces; });
  errno = 0;
  std::ofstream f(path, std::ios::binary);
  if (!f) return write_error(path, errno);
  const bool um = o.pixel_size_um > 0;
  const double s = um ? o.pixel_size_um : 1.0, sy = o.y_up ? -s : s;
  f << "ply\nformat ascii 1.0\ncomment semservo shape from focus; x y in " << (um ? "um" : "px")
    << ", z in um\nelement vertex " << vertices
    << "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
       "property uchar green\nproperty uchar blue\n";
  if (o.mesh) f << "element face " << faces << "\nproperty list uchar int vertex_indices\n";
  f << "end_header\n";
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      if (index[y * w + x] < 0) continue;
      const int t = texture.at<std::uint8_t>(y, x);
      f << fmt::format("{:.3f} {:.3f} {:.3f} {} {} {}\n", x * s, y * sy, height_um.at<float>(y, x),
                       t, t, t);
    }
  if (o.mesh)
    for_each_face(index, w, h,
                  [&](int a, int b, int c) { f << "3 " << a << ' ' << b << ' ' << c << '\n'; });
  f.close();
  if (!f) {
    const int err = errno;
    std::error_code ec;
    std::filesystem::remove(path, ec);
    return write_error(path, err);
  }
  return {};
}

}  // namespace semservo::io
