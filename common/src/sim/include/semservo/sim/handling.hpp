#pragma once
/// Micro-handling in the simulated SEM (issue L): discrete silicon parts on the substrate, the
/// FT-G32 gripper's two fingers on the MM3A, contact-dominated physics (no mass at this scale:
/// grip, adhesion, substrate contact) and the truth tests score pick-and-place against.
///
/// Frames: every position here is in um. Parts lying on the substrate move with the stage;
/// a held or stuck part moves with the gripper. Truth reports parts in the specimen frame
/// (stage coordinates: where on the substrate the part is, so a target "stage x, y" compares
/// directly) and the gripper in the chamber frame (World::Truth::gripper_um).
#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace semservo::sim {

/// The `[handling]` table of the World's TOML (docs/simulator.md, "Micro-handling"). Active only
/// with the specimen preset "handling" (silicon parts on a substrate, gripper close above them).
struct HandlingConfig {
  int part_count = 3;       ///< parts scattered near the field centre
  double part_size_um = 6;  ///< square side
  double part_thickness_um = 2.5;
  double part_max_rotation_deg = 8;         ///< initial rotation, uniform in +-this
  double finger_gap_max_um = 30;            ///< fully open
  double finger_width_um = 40;              ///< each finger, across the gap
  double finger_thickness_um = 20;          ///< finger z extent above its tip
  double finger_stiffness_un_per_um = 2.0;  ///< force per um of finger deflection
  double sensor_noise_un = 0.05;            ///< force-sensor noise, sd
  double hold_force_un = 2.0;               ///< grip force above which the part is held
  double adhesion_probability = 0;          ///< chance a released part sticks to a finger
  double adhesion_force_un = 1.0;           ///< force that detaches a stuck part (touch-off, wipe)
  double collision_force_un = 20;  ///< a finger pressed harder than this on a part/substrate
  double substrate_stiffness_un_per_um = 10;
  double gripper_start_height_um = 60;  ///< finger tips above the substrate at start
};

enum class PartState { on_substrate, held, stuck, dropped };

struct PartTruth {
  int id = 0;
  double x_um = 0, y_um = 0;  ///< centre, specimen frame (stage coordinates)
  double z_um = 0;            ///< bottom face above the stage reference surface
  double rotation_deg = 0;    ///< in the specimen frame
  PartState state = PartState::on_substrate;
};

/// One contact event: "grasp", "drop", "release", "stick", "detach", "substrate_contact",
/// "collision" (a finger force over collision_force_un: a fault).
struct ContactEvent {
  double time_s = 0;
  std::string kind;
  int part = -1;
  double force_un = 0;
};

struct HandlingTruth {
  std::vector<PartTruth> parts;
  std::array<double, 3> gripper_um{};       ///< centre between the finger tips, chamber frame
  double gap_um = 0;                        ///< actual gap (a held part holds it open)
  std::array<double, 2> finger_force_un{};  ///< left, right (true, noise-free)
  double grip_force_un = 0;                 ///< squeeze on the held part
  double max_finger_force_un = 0;           ///< largest finger force since the start
  int held_part = -1;
  int stuck_part = -1;
  bool collision = false;  ///< a collision happened (see events)
  std::vector<ContactEvent> events;
};

}  // namespace semservo::sim
