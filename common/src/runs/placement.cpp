#include "semservo/runs/placement.hpp"

#include <fstream>

#include <fmt/format.h>

namespace semservo::runs {

namespace fs = std::filesystem;
using core::Errc;
using core::Error;

namespace {

constexpr std::array<const char*, 7> kFields = {
    "dx_um", "dy_um", "angle_deg", "error_um", "angle_error_deg", "target_dx_um", "target_dy_um"};

std::array<double*, 7> fields_of(Placement& p) {
  return {&p.dx_um,           &p.dy_um,        &p.angle_deg,   &p.error_um,
          &p.angle_error_deg, &p.target_dx_um, &p.target_dy_um};
}

}  // namespace

int pick_place_phase_number(std::string_view name) {
  for (std::size_t i = 0; i < kPickPlacePhases.size(); ++i)
    if (kPickPlacePhases[i] == name) return static_cast<int>(i) + 1;
  return 0;
}

std::string pick_place_phase_label(int phase) {
  if (phase < 1 || phase > static_cast<int>(kPickPlacePhases.size())) return {};
  return fmt::format("{} {}", static_cast<char>('a' + phase - 1), kPickPlacePhases[phase - 1]);
}

std::optional<std::pair<std::string, std::string>> split_phase_reason(std::string_view reason) {
  const auto colon = reason.find(": ");
  if (colon == std::string_view::npos) return std::nullopt;
  const auto head = reason.substr(0, colon);
  if (pick_place_phase_number(head) == 0) return std::nullopt;
  return std::pair{std::string(head), std::string(reason.substr(colon + 2))};
}

std::optional<Placement> placement_from_json(const nlohmann::json& j) {
  if (!j.is_object()) return std::nullopt;
  Placement p;
  auto out = fields_of(p);
  for (std::size_t i = 0; i < kFields.size(); ++i) {
    auto it = j.find(kFields[i]);
    if (it == j.end() || !it->is_number()) return std::nullopt;
    *out[i] = it->get<double>();
  }
  return p;
}

std::optional<Placement> placement_from_metrics(const std::map<std::string, double>& m) {
  Placement p;
  auto out = fields_of(p);
  for (std::size_t i = 0; i < kFields.size(); ++i) {
    auto it = m.find(kFields[i]);
    if (it == m.end()) return std::nullopt;
    *out[i] = it->second;
  }
  return p;
}

core::Result<Placement> read_placement(const fs::path& run_dir) {
  const fs::path file = run_dir / "placement.json";
  std::ifstream in(file);
  if (!in) return Error(Errc::not_found, fmt::format("no placement in {}", file.string()));
  auto j = nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
  auto p = placement_from_json(j);
  if (!p) {
    return Error(Errc::invalid_argument,
                 fmt::format("{}: not a placement (needs the numbers dx_um, dy_um, angle_deg, "
                             "error_um, angle_error_deg, target_dx_um, target_dy_um)",
                             file.string()));
  }
  return *p;
}

std::string placement_text(const Placement& p) {
  return fmt::format(
      "part moved ({:.2f}, {:.2f}) um, at {:.2f} deg; target ({:g}, {:g}) um: off by {:.2f} "
      "um, {:.2f} deg",
      p.dx_um, p.dy_um, p.angle_deg, p.target_dx_um, p.target_dy_um, p.error_um, p.angle_error_deg);
}

nlohmann::json to_json(const Placement& p) {
  nlohmann::json j = nlohmann::json::object();
  Placement copy = p;
  auto in = fields_of(copy);
  for (std::size_t i = 0; i < kFields.size(); ++i) j[kFields[i]] = *in[i];
  return j;
}

}  // namespace semservo::runs
