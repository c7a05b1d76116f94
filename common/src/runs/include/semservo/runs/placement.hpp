#pragma once
/// What the pick-and-place task leaves for its users (docs/tasks-handling.md): its phases, the
/// "<phase>: <reason>" of a failure, and the placement it measured (placement.json in the run
/// directory, mirrored in the result metrics). Read by the CLI and the dashboard.
#include <array>
#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"

namespace semservo::runs {

/// The phases a..g in order; a progress message starts with the name, metric `phase` is 1..7.
inline constexpr std::array<std::string_view, 7> kPickPlacePhases = {
    "locate", "align", "approach", "grasp", "carry", "release", "verify"};

/// 1..7 for a phase name, 0 for anything else.
int pick_place_phase_number(std::string_view name);
/// "c approach" for phase 3; empty outside 1..7.
std::string pick_place_phase_label(int phase);

/// A failure reason "grasp: force never reached 4 uN" split into ("grasp", "force never ...");
/// nullopt when it does not start with a phase name and ": ".
std::optional<std::pair<std::string, std::string>> split_phase_reason(std::string_view reason);

/// placement.json: {"dx_um","dy_um","angle_deg","error_um","angle_error_deg","target_dx_um",
/// "target_dy_um"}, the part's displacement and rotation as measured by image at the end.
struct Placement {
  double dx_um = 0, dy_um = 0, angle_deg = 0;
  double error_um = 0, angle_error_deg = 0;
  double target_dx_um = 0, target_dy_um = 0;
};

/// From the JSON object; nullopt when a field is missing or not a number.
std::optional<Placement> placement_from_json(const nlohmann::json& j);
/// From result metrics of the same names; nullopt unless all seven are there.
std::optional<Placement> placement_from_metrics(const std::map<std::string, double>& m);
/// `run_dir`/placement.json; not_found when absent, invalid_argument naming the file when it
/// is not a placement.
core::Result<Placement> read_placement(const std::filesystem::path& run_dir);

/// "part moved (19.93, 0.12) um, at 0.30 deg; target (20, 0) um: off by 0.14 um, 0.30 deg"
std::string placement_text(const Placement& p);
/// placement.json's fields as a JSON object.
nlohmann::json to_json(const Placement& p);

}  // namespace semservo::runs
