#include <algorithm>
#include <cmath>

#include "semservo/sim/handling_model.hpp"

namespace semservo::sim {
namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kDegRad = kPi / 180.0;
constexpr double kFingerLengthUm = 1500;  // GripperGeometry's finger length
/// A part's bottom this close to the substrate rests on it (opening the jaws releases it).
constexpr double kOnSubstrateUm = 0.05;
/// Lateral travel of the gripper, with a stuck part touching the substrate, that wipes it off.
constexpr double kWipeUm = 1.0;
/// Parallel jaws square a part to within this (a residual drawn at each squaring).
constexpr double kSquareResidualDeg = 0.15;
constexpr double kTol = 1e-9;

/// Angle wrapped to [-pi/4, pi/4): a square is the same every quarter turn.
double wrap_quarter(double a) {
  const double q = kPi / 2;
  return a - q * std::floor((a + q / 2) / q);
}

}  // namespace

HandlingModel::HandlingModel(const HandlingConfig& cfg, std::uint64_t seed,
                             double stage_rotation_deg, const HandlingInputs& start)
    : cfg_(cfg),
      rng_(mix64(seed, 0x4A4D1ull)),
      cphi_(std::cos(stage_rotation_deg * kDegRad)),
      sphi_(std::sin(stage_rotation_deg * kDegRad)),
      in_(start) {
  sx_ = cphi_ * start.stage_um[0] - sphi_ * start.stage_um[1];
  sy_ = sphi_ * start.stage_um[0] + cphi_ * start.stage_um[1];
  tip_z_ = start.gripper_um[2];
  const double v = std::clamp(start.gripper_v, 0.0, 150.0) / 150.0;
  gap_ = cfg_.finger_gap_max_um * (1 - v * v);
  scatter(start);
}

void HandlingModel::scatter(const HandlingInputs& start) {
  // Part 0 lies 15-20 um before the tips near their centre line, every other part 28-65 um
  // before them (so at least 8 um in front of part 0) within +-40 um across, all at least 3
  // sides apart: part 0 is the one nearest the tips, and the fingers lowered around it find no
  // other part under them (they all lie before the tips). The area widens if they do not fit.
  const double min_d = 3 * cfg_.part_size_um;
  double half_w = 40, depth = 37;
  for (int i = 0; i < cfg_.part_count; ++i) {
    for (int attempt = 0;; ++attempt) {
      if (attempt > 0 && attempt % 500 == 0) half_w *= 1.2, depth *= 1.2;
      const double cx = start.gripper_um[0] + (i == 0 ? 15 : half_w) * (2 * rng_.uniform() - 1);
      const double cy =
          start.gripper_um[1] - (i == 0 ? 15 + 5 * rng_.uniform() : 28 + depth * rng_.uniform());
      const bool free = std::none_of(parts_.begin(), parts_.end(), [&](const Part& q) {
        return std::hypot(q.x + sx_ - cx, q.y + sy_ - cy) < min_d;
      });
      if (!free) continue;
      Part p;
      p.x = cx - sx_, p.y = cy - sy_;
      p.rot = cfg_.part_max_rotation_deg * kDegRad * (2 * rng_.uniform() - 1);
      parts_.push_back(p);
      break;
    }
  }
}

double HandlingModel::width_across(const Part& p) const {
  // Fingers close along chamber x: the part's extent along x.
  return cfg_.part_size_um * (std::abs(std::cos(p.rot)) + std::abs(std::sin(p.rot)));
}

std::array<double, 3> HandlingModel::chamber_of(const Part& p) const {
  if (p.state == PartState::on_substrate || p.state == PartState::dropped)
    return {p.x + sx_, p.y + sy_, in_.stage_um[2] + p.z};
  double x = p.x;
  if (p.state == PartState::stuck)
    x = (p.finger == 0 ? -1 : 1) * std::max(0.0, 0.5 * (gap_ - width_across(p)));
  return {in_.gripper_um[0] + x, in_.gripper_um[1] + p.y, tip_z_ + p.z};
}

void HandlingModel::event(const char* kind, int part, double force_un) {
  events_.push_back({in_.time_s, kind, part, force_un});
}

void HandlingModel::update(const HandlingInputs& in) {
  const double prev_rel_x = in_.gripper_um[0] - sx_, prev_rel_y = in_.gripper_um[1] - sy_;
  const double prev_h = tip_z_ - in_.stage_um[2];  // tip above the substrate before this step
  in_ = in;
  sx_ = cphi_ * in.stage_um[0] - sphi_ * in.stage_um[1];
  sy_ = sphi_ * in.stage_um[0] + cphi_ * in.stage_um[1];
  // The gripper's lateral travel over the substrate (a wipe, when a stuck part touches it).
  const double lateral =
      std::hypot(in.gripper_um[0] - sx_ - prev_rel_x, in.gripper_um[1] - sy_ - prev_rel_y);
  tip_z_ = prev_h + in.stage_um[2];
  std::array<double, 2> contact{};
  resolve_contacts(in, contact);
  const double v = std::clamp(in.gripper_v, 0.0, 150.0) / 150.0;
  const double squeeze = resolve_grip(cfg_.finger_gap_max_um * (1 - v * v));
  detach_stuck(contact, lateral);
  grip_force_ = squeeze;
  for (int f = 0; f < 2; ++f) finger_force_[f] = squeeze + contact[f];
  const double peak = std::max(finger_force_[0], finger_force_[1]);
  max_force_ = std::max(max_force_, peak);
  const double vertical = contact[0] + contact[1];
  if (vertical > 0 && !in_contact_)
    event("substrate_contact", contact_part_ >= 0 ? contact_part_ : -1, vertical);
  in_contact_ = vertical > 0;
  if (peak > cfg_.collision_force_un && !over_limit_) {
    event("collision", contact_part_ >= 0 ? contact_part_ : -1, peak);
    collision_ = true;
  }
  over_limit_ = peak > cfg_.collision_force_un;
}

void HandlingModel::resolve_contacts(const HandlingInputs& in, std::array<double, 2>& contact_un) {
  // The tip was at prev_h above the substrate (tip_z_ holds it on the new stage z): a part
  // under a finger stops the finger only if the finger came down onto it from above.
  const double sz = in.stage_um[2], prev_h = tip_z_ - sz;
  const double gx = in.gripper_um[0], gy = in.gripper_um[1];
  const double t = cfg_.part_thickness_um;
  double floor = sz;  // the substrate under both fingers
  int who = -1;
  std::array<bool, 2> on{true, true};
  for (std::size_t i = 0; i < parts_.size(); ++i) {
    const Part& p = parts_[i];
    if (p.state == PartState::held || p.state == PartState::stuck) {
      // A carried part's bottom meets the substrate: the finger(s) carrying it stop.
      const double f = sz - p.z;
      if (f > floor + kTol) {
        floor = f, who = static_cast<int>(i);
        on = p.state == PartState::held ? std::array<bool, 2>{true, true}
                                        : std::array<bool, 2>{p.finger == 0, p.finger == 1};
      }
      continue;
    }
    if (prev_h < p.z + t - kTol) continue;  // beside or below its top: no landing on it
    const auto c = chamber_of(p);
    const double e = 0.5 * width_across(p);
    const double ly = c[1] - gy;
    if (c[1] + e <= gy || c[1] - e >= gy + kFingerLengthUm) continue;
    const double w = cfg_.finger_width_um * std::min(1.0, 0.5 + std::max(0.0, ly) / 200.0);
    const double inner = 0.5 * gap_;
    const std::array<bool, 2> under{c[0] + e > gx - inner - w && c[0] - e < gx - inner - 1e-6,
                                    c[0] - e < gx + inner + w && c[0] + e > gx + inner + 1e-6};
    if (!under[0] && !under[1]) continue;
    const double top = sz + p.z + t;
    if (top > floor + kTol) {
      floor = top, who = static_cast<int>(i), on = under;
    } else if (std::abs(top - floor) <= kTol && who == static_cast<int>(i)) {
      on[0] = on[0] || under[0], on[1] = on[1] || under[1];
    }
  }
  tip_z_ = std::max(in.gripper_um[2], floor);
  const double pen = tip_z_ - in.gripper_um[2];
  contact_un = {0, 0};
  contact_part_ = -2;
  if (pen <= 0) return;
  contact_part_ = who;
  const double force = cfg_.substrate_stiffness_un_per_um * pen;
  const int n = (on[0] ? 1 : 0) + (on[1] ? 1 : 0);
  for (int f = 0; f < 2; ++f)
    if (on[f]) contact_un[f] = force / n;
}

double HandlingModel::resolve_grip(double gap_cmd) {
  const double gx = in_.gripper_um[0], gy = in_.gripper_um[1];
  const double k = cfg_.finger_stiffness_un_per_um;
  // The part between the jaws nearest the centre line: held, stuck or lying in the gap.
  int best = -1;
  double best_rx = 1e300;
  for (std::size_t i = 0; i < parts_.size(); ++i) {
    const Part& p = parts_[i];
    const auto c = chamber_of(p);
    const double rx = c[0] - gx, ry = c[1] - gy;
    const double overlap_z =
        std::min(c[2] + cfg_.part_thickness_um, tip_z_ + cfg_.finger_thickness_um) -
        std::max(c[2], tip_z_);
    const bool between = p.state == PartState::held || p.state == PartState::stuck ||
                         (overlap_z > 0 && ry >= -0.25 * cfg_.part_size_um &&
                          ry <= kFingerLengthUm && std::abs(rx) < 0.5 * gap_);
    if (between && std::abs(rx) < best_rx) best = static_cast<int>(i), best_rx = std::abs(rx);
  }
  gap_ = gap_cmd;
  if (best < 0) return 0;
  Part& p = parts_[static_cast<std::size_t>(best)];
  const auto c = chamber_of(p);
  if (gap_cmd >= width_across(p)) {
    // Open: the inner faces only push a part lying in the gap towards the centre line.
    if (p.state == PartState::on_substrate) {
      const double lim = 0.5 * (gap_cmd - width_across(p));
      p.x = gx + std::clamp(c[0] - gx, -lim, lim) - sx_;
    } else if (p.state == PartState::held) {
      release(p, static_cast<std::size_t>(best), 0);
    }
    return 0;
  }
  if (std::abs(wrap_quarter(p.rot)) > 0.2 * kDegRad || p.state != PartState::held) {
    // Squeezed: pushed to the centre line and squared by the parallel jaws.
    if (std::abs(wrap_quarter(p.rot)) > 0.2 * kDegRad)
      p.rot = kSquareResidualDeg * kDegRad * (2 * rng_.uniform() - 1);
    if (p.state == PartState::on_substrate) p.x = gx - sx_;
  }
  const double w = width_across(p);
  const double force = k * std::max(0.0, w - gap_cmd);
  gap_ = std::max(gap_cmd, w);
  if (p.state != PartState::held && force > cfg_.hold_force_un) {
    // Grasped: from now on it moves with the gripper.
    const auto now = chamber_of(p);
    p.x = 0, p.y = now[1] - gy, p.z = now[2] - tip_z_;
    p.state = PartState::held;
    event("grasp", best, force);
  } else if (p.state == PartState::held && force < cfg_.hold_force_un) {
    release(p, static_cast<std::size_t>(best), force);
  }
  return force;
}

void HandlingModel::release(Part& p, std::size_t id, double force_un) {
  const auto c = chamber_of(p);
  const double bottom = c[2] - in_.stage_um[2];
  const int i = static_cast<int>(id);
  if (bottom > kOnSubstrateUm) {
    // Lifted: it falls where it is.
    p.x = c[0] - sx_, p.y = c[1] - sy_, p.z = 0;
    p.state = PartState::on_substrate;
    event("drop", i, force_un);
    return;
  }
  event("release", i, force_un);
  if (rng_.uniform() < cfg_.adhesion_probability) {
    // Adhesion (van der Waals, capillary): it stays on one finger's inner face.
    p.finger = rng_.uniform() < 0.5 ? 0 : 1;
    p.state = PartState::stuck;
    p.wipe_um = 0;
    event("stick", i, force_un);
    return;
  }
  p.x = c[0] - sx_, p.y = c[1] - sy_, p.z = 0;
  p.state = PartState::on_substrate;
}

void HandlingModel::detach_stuck(const std::array<double, 2>& contact_un, double lateral_um) {
  for (std::size_t i = 0; i < parts_.size(); ++i) {
    Part& p = parts_[i];
    if (p.state != PartState::stuck) continue;
    const bool touching = contact_part_ == static_cast<int>(i);
    if (!touching) {
      p.wipe_um = 0;
      continue;
    }
    const double press = contact_un[0] + contact_un[1];
    p.wipe_um += lateral_um;
    // Touch-off (pressed on the substrate) or a wipe (dragged along it while touching).
    if (press <= cfg_.adhesion_force_un && p.wipe_um < kWipeUm) continue;
    const auto c = chamber_of(p);
    p.x = c[0] - sx_, p.y = c[1] - sy_, p.z = 0;
    p.state = PartState::on_substrate;
    event("detach", static_cast<int>(i), press);
  }
}

HandlingTruth HandlingModel::truth() const {
  HandlingTruth t;
  const double phi = std::atan2(sphi_, cphi_);
  for (std::size_t i = 0; i < parts_.size(); ++i) {
    const Part& p = parts_[i];
    const auto c = chamber_of(p);
    const double xs = c[0] - sx_, ys = c[1] - sy_;
    PartTruth pt;
    pt.id = static_cast<int>(i);
    // Specimen frame in stage axes: R(-phi) (chamber - stage displacement).
    pt.x_um = cphi_ * xs + sphi_ * ys;
    pt.y_um = -sphi_ * xs + cphi_ * ys;
    pt.z_um = c[2] - in_.stage_um[2];
    pt.rotation_deg = wrap_quarter(p.rot - phi) / kDegRad;
    pt.state = p.state;
    if (p.state == PartState::held) t.held_part = pt.id;
    if (p.state == PartState::stuck) t.stuck_part = pt.id;
    t.parts.push_back(pt);
  }
  t.gripper_um = {in_.gripper_um[0], in_.gripper_um[1], tip_z_};
  t.gap_um = gap_;
  t.finger_force_un = finger_force_;
  t.grip_force_un = grip_force_;
  t.max_finger_force_un = max_force_;
  t.collision = collision_;
  t.events = events_;
  return t;
}

std::vector<PartPose> HandlingModel::poses() const {
  std::vector<PartPose> out;
  for (std::size_t i = 0; i < parts_.size(); ++i) {
    const Part& p = parts_[i];
    PartPose pp;
    pp.id = static_cast<int>(i);
    pp.rotation_rad = p.rot;
    pp.carried = p.state == PartState::held || p.state == PartState::stuck;
    const auto c = chamber_of(p);
    pp.bottom_um = c[2] - in_.stage_um[2];
    pp.x_um = pp.carried ? c[0] - in_.gripper_um[0] : p.x;
    pp.y_um = pp.carried ? c[1] - in_.gripper_um[1] : p.y;
    out.push_back(pp);
  }
  return out;
}

}  // namespace semservo::sim
