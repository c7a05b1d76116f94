// Smooth surface approximation of scattered heights, after D'Errico's gridfit (thesis listing
// 4.1): a bilinear grid fitted to the data in least squares with a second-difference penalty.
#include <algorithm>
#include <array>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include <Eigen/Sparse>
#include <Eigen/SparseCholesky>

#include "semservo/vision/focus_stack.hpp"

namespace semservo::vision {

cv::Mat fit_smooth_surface(const cv::Mat& values, const cv::Mat& mask, double smoothness,
                           int node_spacing_px, double edge_scale) {
  if (values.empty() || values.type() != CV_32FC1)
    throw std::invalid_argument("fit_smooth_surface: values must be a non-empty CV_32FC1 map");
  if (mask.size() != values.size() || mask.type() != CV_8UC1)
    throw std::invalid_argument("fit_smooth_surface: mask must be CV_8UC1 of the values' size");
  if (node_spacing_px < 1)
    throw std::invalid_argument("fit_smooth_surface: node spacing must be >= 1 px");
  if (!(smoothness > 0) || !std::isfinite(smoothness))
    throw std::invalid_argument("fit_smooth_surface: smoothness must be a positive number");
  if (!(edge_scale >= 0) || !std::isfinite(edge_scale))
    throw std::invalid_argument(
        "fit_smooth_surface: edge scale must be 0 (off) or a positive number");

  const int rows = values.rows, cols = values.cols, g = node_spacing_px;
  const int nx = (cols - 1 + g - 1) / g + 1, ny = (rows - 1 + g - 1) / g + 1;
  const int n_nodes = nx * ny;
  auto node = [nx](int i, int j) { return i * nx + j; };

  // Normal equations accumulated per grid cell: 4x4 blocks of A^T A and A^T z.
  const int cells_x = std::max(1, nx - 1), cells_y = std::max(1, ny - 1);
  std::vector<double> ata(static_cast<std::size_t>(cells_x) * cells_y * 16, 0.0);
  Eigen::VectorXd atz = Eigen::VectorXd::Zero(n_nodes);
  long n_data = 0;
  for (int r = 0; r < rows; ++r) {
    const float* v = values.ptr<float>(r);
    const std::uint8_t* m = mask.ptr<std::uint8_t>(r);
    const int ci = std::min(r / g, cells_y - 1);
    const double fy = std::clamp((r - ci * g) / static_cast<double>(g), 0.0, 1.0);
    for (int c = 0; c < cols; ++c) {
      if (!m[c] || !std::isfinite(v[c])) continue;
      const int cj = std::min(c / g, cells_x - 1);
      const double fx = std::clamp((c - cj * g) / static_cast<double>(g), 0.0, 1.0);
      const double w[4] = {(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy};
      const int ids[4] = {node(ci, cj), node(ci, std::min(cj + 1, nx - 1)),
                          node(std::min(ci + 1, ny - 1), cj),
                          node(std::min(ci + 1, ny - 1), std::min(cj + 1, nx - 1))};
      double* block = &ata[(static_cast<std::size_t>(ci) * cells_x + cj) * 16];
      for (int a = 0; a < 4; ++a) {
        atz[ids[a]] += w[a] * v[c];
        for (int b = 0; b < 4; ++b) block[a * 4 + b] += w[a] * w[b];
      }
      ++n_data;
    }
  }
  if (n_data == 0) throw std::invalid_argument("fit_smooth_surface: no valid sample");

  std::vector<Eigen::Triplet<double>> trip;
  trip.reserve(static_cast<std::size_t>(cells_x) * cells_y * 16 +
               static_cast<std::size_t>(n_nodes) * 18);
  for (int ci = 0; ci < cells_y; ++ci)
    for (int cj = 0; cj < cells_x; ++cj) {
      const double* block = &ata[(static_cast<std::size_t>(ci) * cells_x + cj) * 16];
      const int ids[4] = {node(ci, cj), node(ci, std::min(cj + 1, nx - 1)),
                          node(std::min(ci + 1, ny - 1), cj),
                          node(std::min(ci + 1, ny - 1), std::min(cj + 1, nx - 1))};
      for (int a = 0; a < 4; ++a)
        for (int b = 0; b < 4; ++b)
          if (block[a * 4 + b] != 0) trip.emplace_back(ids[a], ids[b], block[a * 4 + b]);
    }

  // Second differences along x and y (gridfit's "gradient" regulariser), weighted so that
  // smoothness = 1 balances the data term and the penalty per node.
  std::vector<std::array<int, 3>> reg;
  for (int i = 0; i < ny; ++i)
    for (int j = 1; j + 1 < nx; ++j) reg.push_back({node(i, j - 1), node(i, j), node(i, j + 1)});
  for (int j = 0; j < nx; ++j)
    for (int i = 1; i + 1 < ny; ++i) reg.push_back({node(i - 1, j), node(i, j), node(i + 1, j)});
  const auto n_reg = static_cast<long>(reg.size());
  const double lambda = n_reg > 0 ? smoothness * static_cast<double>(n_data) / n_reg : 0.0;
  // A whisper of Tikhonov keeps the system definite when the data are nearly collinear.
  const double ridge = 1e-9 * (static_cast<double>(n_data) / n_nodes + lambda);
  const std::size_t n_data_trip = trip.size();

  // Edge-preserving variant: iteratively reweighted least squares with a Cauchy penalty on the
  // second differences, w = 1 / (1 + (d / edge_scale)^2). A cliff far above edge_scale (a
  // gripper finger over the stage) stops costing the square of its height, so the fit no
  // longer smears it over several nodes; noise well below edge_scale is smoothed as before.
  std::vector<double> weight(reg.size(), 1.0);
  const int passes = edge_scale > 0 ? 6 : 1;
  Eigen::VectorXd z;
  for (int pass = 0; pass < passes; ++pass) {
    trip.resize(n_data_trip);
    for (std::size_t r = 0; r < reg.size(); ++r) {
      const double c[3] = {1, -2, 1};
      const double l = lambda * weight[r];
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) trip.emplace_back(reg[r][a], reg[r][b], l * c[a] * c[b]);
    }
    for (int k = 0; k < n_nodes; ++k) trip.emplace_back(k, k, ridge);
    Eigen::SparseMatrix<double> normal(n_nodes, n_nodes);
    normal.setFromTriplets(trip.begin(), trip.end());
    Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>> solver(normal);
    if (solver.info() != Eigen::Success)
      throw std::runtime_error("fit_smooth_surface: the normal equations could not be factorised");
    z = solver.solve(atz);
    if (pass + 1 < passes)
      for (std::size_t r = 0; r < reg.size(); ++r) {
        const double d = (z[reg[r][0]] - 2 * z[reg[r][1]] + z[reg[r][2]]) / edge_scale;
        weight[r] = 1.0 / (1.0 + d * d);
      }
  }

  cv::Mat out(rows, cols, CV_32FC1);
  for (int r = 0; r < rows; ++r) {
    const int ci = std::min(r / g, cells_y - 1);
    const double fy = std::clamp((r - ci * g) / static_cast<double>(g), 0.0, 1.0);
    float* o = out.ptr<float>(r);
    for (int c = 0; c < cols; ++c) {
      const int cj = std::min(c / g, cells_x - 1);
      const double fx = std::clamp((c - cj * g) / static_cast<double>(g), 0.0, 1.0);
      const int i1 = std::min(ci + 1, ny - 1), j1 = std::min(cj + 1, nx - 1);
      o[c] = static_cast<float>((1 - fx) * (1 - fy) * z[node(ci, cj)] +
                                fx * (1 - fy) * z[node(ci, j1)] + (1 - fx) * fy * z[node(i1, cj)] +
                                fx * fy * z[node(i1, j1)]);
    }
  }
  return out;
}

}  // namespace semservo::vision
