#pragma once
// A drift-compensation run's trajectory (trajectory.csv) read back and scored against the
// simulator's true drift; shared by the drift tests of every scan backend.
#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <catch2/catch.hpp>

#include "semservo/client/tasks.hpp"
#include "semservo/sim/drift.hpp"

namespace semservo::test {

namespace pb = semservo::v1;

struct Row {
  double t_s, dx, dy, conf, bsx, bsy, rdx, rdy;
  bool estimated;
};

inline std::vector<Row> read_trajectory(const std::filesystem::path& p) {
  std::ifstream f(p);
  std::string line;
  std::getline(f, line);
  REQUIRE(line.rfind("frame_sequence,t_s,dx_px,dy_px", 0) == 0);
  std::vector<Row> rows;
  while (std::getline(f, line)) {
    std::vector<double> v;
    std::stringstream ss(line);
    std::string item;
    while (std::getline(ss, item, ',')) v.push_back(std::stod(item));
    REQUIRE(v.size() == 11);
    rows.push_back({v[1], v[2], v[3], v[5], v[9], v[10], v[7], v[8], v[6] != 0});
  }
  return rows;
}

/// RMS distance between the estimated trajectory and the true drift since the reference, in image
/// pixels for an image rotated by theta_rad (the true image rotation).
inline double rms_vs_truth(const std::vector<Row>& rows, const pb::TaskResult& r,
                           const std::string& preset, double& truth_span_px, double theta_rad = 0) {
  sim::DriftModel truth(sim::DriftConfig::preset(preset), 1, false);
  const double t_ref = r.metrics().at("t_ref_s"), px_nm = r.metrics().at("pixel_size_nm");
  double x0, y0;
  truth.displacement_nm(t_ref, x0, y0);
  double sum = 0;
  int n = 0;
  truth_span_px = 0;
  for (const Row& row : rows) {
    if (!row.estimated) continue;
    double x, y;
    truth.displacement_nm(t_ref + row.t_s, x, y);
    const double ux = (x - x0) / px_nm, uy = (y - y0) / px_nm;
    const double tx = ux * std::cos(theta_rad) + uy * std::sin(theta_rad),
                 ty = -ux * std::sin(theta_rad) + uy * std::cos(theta_rad);
    truth_span_px = std::max(truth_span_px, std::hypot(tx, ty));
    sum += (row.dx - tx) * (row.dx - tx) + (row.dy - ty) * (row.dy - ty);
    ++n;
  }
  REQUIRE(n > 0);
  return std::sqrt(sum / n);
}

}  // namespace semservo::test
