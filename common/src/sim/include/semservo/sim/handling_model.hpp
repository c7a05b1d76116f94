#pragma once
/// The micro-handling physics of the simulated SEM (issue L), as a pure model: parts on the
/// substrate, the gripper's two fingers and their contacts (docs/simulator.md,
/// "Micro-handling"). Time, the stage displacement, the manipulator's commanded position and
/// the gripper's actuation voltage are inputs; update() moves the state to them.
///
/// Frames (um): the chamber frame is the scan's (x right, y down, z up from the stage reference
/// surface at stage z = 0); the fingers lie along +y from their tips, the gap along x. The
/// specimen frame is the chamber frame translated by the stage displacement (the Specimen's
/// own coordinates: chamber = specimen + R(stage rotation) stage_xy + drift); truth() turns it
/// into stage axes as handling.hpp says. Drift moves the image of both alike and is no input.
#include <algorithm>
#include <array>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "semservo/sim/handling.hpp"
#include "semservo/sim/random.hpp"

namespace semservo::sim {

/// What drives the model at one instant.
struct HandlingInputs {
  double time_s = 0;
  std::array<double, 3> stage_um{};  ///< true stage displacement, stage axes (z raises the stage)
  /// Commanded centre between the finger tips, chamber frame: x, y and the tip height; contact
  /// may hold the real tip above the commanded height.
  std::array<double, 3> gripper_um{};
  double gripper_v = 0;  ///< actuation voltage, 0..150 V
};

/// Pose of one part for rendering: specimen frame while it lies on the substrate, the gripper's
/// frame (offset from the centre between the tips, chamber axes) while held or stuck.
struct PartPose {
  int id = 0;
  double x_um = 0, y_um = 0;
  double rotation_rad = 0;  ///< chamber axes (specimen-frame axes are the chamber's)
  double bottom_um = 0;     ///< bottom face above the substrate
  bool carried = false;     ///< held or stuck: moves with the gripper
};

/// Thread safety: none (the World calls it under its lock).
class HandlingModel {
 public:
  /// Scatters cfg.part_count parts before the finger tips (chamber y < tip y), for the gripper
  /// at `start` and the stage at `start.stage_um`: part 0 15-20 um before the tips within
  /// +-15 um across (the part nearest the tips), the others 28-65 um before them within +-40 um,
  /// all at least 3 sides apart, so that the fingers lowered around part 0 find no other part
  /// under them. Randomness (positions, rotations, jaw squaring, adhesion) comes from `seed`.
  HandlingModel(const HandlingConfig& cfg, std::uint64_t seed, double stage_rotation_deg,
                const HandlingInputs& start);

  /// Moves the state to `in`: contacts, squeeze, grasp, drop, release, sticking and detaching.
  void update(const HandlingInputs& in);

  /// Truth at the last update (parts in stage axes, gripper in the chamber frame).
  HandlingTruth truth() const;
  /// Real tip height (chamber z): the commanded one, or higher where a contact holds it.
  double tip_z_um() const { return tip_z_; }
  /// Real gap between the fingers (a squeezed part holds it open).
  double gap_um() const { return gap_; }
  /// The force the FT-G32 sensor feels (true, noise-free): the larger finger's force, i.e. the
  /// squeeze plus that finger's share of a vertical contact.
  double sensor_force_un() const { return std::max(finger_force_[0], finger_force_[1]); }
  /// Every part's pose now, for the renderer.
  std::vector<PartPose> poses() const;
  const HandlingConfig& config() const { return cfg_; }

 private:
  struct Part {
    double x = 0, y = 0;  ///< specimen frame (on the substrate) or offset in the gripper frame
    double z = 0;         ///< bottom above the substrate (on it: 0); carried: offset from the tip
    double rot = 0;       ///< rad, chamber axes
    PartState state = PartState::on_substrate;
    int finger = 0;      ///< the finger a stuck part sticks to: 0 left (-x), 1 right
    double wipe_um = 0;  ///< lateral travel while a stuck part touches the substrate
  };
  /// Chamber position of part p (x, y) and its bottom's chamber height.
  std::array<double, 3> chamber_of(const Part& p) const;
  /// Lifts the tip out of the substrate, parts under a finger and carried parts' bottoms;
  /// the vertical contact force per finger.
  void resolve_contacts(const HandlingInputs& in, std::array<double, 2>& contact_un);
  /// Squeezes, centres and squares a part between the fingers; pushes others by the inner
  /// faces; grasp and release/drop transitions. Returns the squeeze force.
  double resolve_grip(double gap_cmd_um);
  /// The jaws let go of held part p: it drops (lifted) or is released, and may stick.
  void release(Part& p, std::size_t id, double force_un);
  void detach_stuck(const std::array<double, 2>& contact_un, double lateral_um);
  void event(const char* kind, int part, double force_un);
  void scatter(const HandlingInputs& start);
  double width_across(const Part& p) const;

  HandlingConfig cfg_;
  Rng rng_;
  double cphi_ = 1, sphi_ = 0;
  std::vector<Part> parts_;
  // The inputs of the last update and the state they gave.
  HandlingInputs in_;
  double sx_ = 0, sy_ = 0;  ///< stage displacement in the chamber frame
  double tip_z_ = 0, gap_ = 0;
  std::array<double, 2> finger_force_{};
  double grip_force_ = 0, max_force_ = 0;
  /// Which contact held the tip up: -2 none, -1 substrate, else the part id.
  int contact_part_ = -2;
  bool in_contact_ = false, over_limit_ = false, collision_ = false;
  std::vector<ContactEvent> events_;
};

}  // namespace semservo::sim
