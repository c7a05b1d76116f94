// pick-and-place (issue L): pick a part, carry it, place it, under SEM vision, as one
// supervised task in seven phases (locate, align, approach, grasp, carry, release, verify).
// docs/tasks/pick-and-place.md has the contract; pick_place.hpp the cell the phases share.
#include <cmath>

#include <fmt/format.h>

#include "pick_place.hpp"
#include "semservo/tasks/builtin.hpp"

namespace semservo::tasks {

namespace {

using handling::Cell;
using handling::Phase;

class PickPlaceTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    Cell c(ctx, handling::PickPlaceParams::from(ctx.params()));
    if (auto st = c.open()) return st;
    using Fn = core::Status (*)(Cell&);
    const std::pair<Phase, Fn> phases[] = {
        {Phase::locate, handling::locate},     {Phase::align, handling::align},
        {Phase::approach, handling::approach}, {Phase::grasp, handling::grasp},
        {Phase::carry, handling::carry},       {Phase::release, handling::release},
        {Phase::verify, handling::verify}};
    for (const auto& [phase, fn] : phases) {
      c.enter(phase);
      const core::Status st = c.fail_on(fn(c));
      c.end_phase();
      ctx.result_metric("sim_s", c.elapsed_sim_s());
      if (st) {
        ctx.result_info("failed_phase", handling::phase_name(phase));
        (void)c.write_records(nullptr);
        return st;
      }
    }
    ctx.result_metric("grip_force_un", c.plan.grip_reading_un);
    ctx.result_info("sticking", c.plan.sticking ? "detected and released" : "none");
    return {};
  }
};

std::vector<ParamSpec> pick_place_params() {
  constexpr double nan = handling::kNaN;
  return {
      number_param("target_dx_um", 20, -200, 200, "um",
                   "where the part must end: displacement on the substrate, stage x"),
      number_param("target_dy_um", 0, -200, 200, "um", "the same, stage y"),
      number_param("target_rotation_deg", nan, -45, 45, "deg",
                   "the part's final angle to the stage x axis (NaN: the fingers' angle)"),
      text_param("part_roi", "", {},
                 "x,y,w,h px of the part to pick (empty: the part nearest the finger tips)"),
      text_param("part_template", "", {}, "path of a taught template PNG (optional)"),
      number_param("part_size_um", 6, 0.5, 100, "um", "the part's side, for segmentation"),
      number_param("grip_force_un", 4, 0.1, 100, "uN", "target grip force"),
      number_param("max_force_un", 8, 0.2, 200, "uN", "hard force limit, never exceeded"),
      number_param("approach_margin_um", 3, 0.5, 50, "um",
                   "stop this far above the measured depth before a fresh measurement"),
      number_param("lift_um", 15, 1, 200, "um", "lift for the carry"),
      text_param("release_strategy", "both", {"touch-off", "wipe", "both"},
                 "what frees a part stuck to a finger"),
      number_param("min_snr_db", nan, -100, 100, "dB", "optional SNR floor of the quality gate")};
}

}  // namespace

core::Status register_handling_tasks(TaskRegistry& registry) {
  return add_tasks(
      registry,
      {task_info<PickPlaceTask>(
          "pick-and-place",
          "pick a part with the gripper, carry it by the stage and place it at a target, under "
          "SEM vision and force control",
          TaskAccess::holds_imaging, pick_place_params())});
}

}  // namespace semservo::tasks
