#include "astigmatism.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace semservo::sim {

namespace {
constexpr double kRad = M_PI / 180.0;
constexpr double kRefWdMm = 10, kRefKv = 15;
}  // namespace

std::array<double, 2> intrinsic_astigmatism_um(const WorldConfig& cfg, double t_s, double wd_mm,
                                               double kv) {
  const double two_theta = 2 * cfg.astig_angle_deg * kRad;
  const double x0 = cfg.astig_x_um + cfg.astig_um * std::cos(two_theta);
  const double y0 = cfg.astig_y_um + cfg.astig_um * std::sin(two_theta);
  if (x0 == 0 && y0 == 0) return {0.0, 0.0};
  const double t_h = t_s / 3600.0;
  const double phi = 2 * cfg.astig_drift_deg_per_h * t_h * kRad;  // the line foci turn by phi/2
  const double scale = std::pow(wd_mm / kRefWdMm, cfg.astig_wd_exponent) *
                       std::pow(kRefKv / kv, cfg.astig_kv_exponent) *
                       std::max(0.0, 1 + cfg.astig_growth_per_h * t_h);
  const double c = std::cos(phi), s = std::sin(phi);
  return {scale * (c * x0 - s * y0), scale * (s * x0 + c * y0)};
}

void WorldConfig::apply_astigmatism_preset(const std::string& name) {
  if (name == "none") {
    astig_x_um = astig_y_um = astig_um = 0;
    return;
  }
  if (name == "visible_10kx") {
    astig_x_um = astig_y_um = 0;
    astig_um = 150;
    astig_angle_deg = 30;
    stigmator_um_per_pct = 5;
    return;
  }
  throw std::invalid_argument("astigmatism: preset '" + name +
                              "' is not one of none, visible_10kx");
}

}  // namespace semservo::sim
