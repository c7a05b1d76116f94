#pragma once
/// Internal to semservo::sim: the intrinsic astigmatism of the objective lens over time, lens
/// setting and beam energy (docs/simulator.md, "Astigmatism").
#include <array>

#include "semservo/sim/world.hpp"

namespace semservo::sim {

/// Focal split components (um, stigmator axes: x splits along 0/90 deg, y along 45/135 deg) of
/// `cfg`'s astigmatism at world time t_s with the lens focused at wd_mm and the beam at kv:
/// A = (WD / 10 mm)^p_wd (15 kV / kv)^p_kv (1 + g t) R(2 w t) A0, with A0 the configured split at
/// the reference lens, g the growth and w the turn rate of the line foci (t in hours). Exactly
/// {0, 0} when nothing is configured, so that the default frames stay as they were.
std::array<double, 2> intrinsic_astigmatism_um(const WorldConfig& cfg, double t_s, double wd_mm,
                                               double kv);

}  // namespace semservo::sim
