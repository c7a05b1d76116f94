#include <filesystem>
#include <fstream>

#include <catch2/catch.hpp>

#include "semservo/runs/placement.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

nlohmann::json placement_json() {
  return {{"dx_um", 19.93},     {"dy_um", 0.12},          {"angle_deg", 0.3},
          {"error_um", 0.14},   {"angle_error_deg", 0.3}, {"target_dx_um", 20.0},
          {"target_dy_um", 0.0}};
}

fs::path fresh_dir(const std::string& name) {
  auto d = fs::temp_directory_path() / ("semservo-placement-" + name);
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

}  // namespace

TEST_CASE("pick-and-place phases: labels a..g, numbers, and failure reasons", "[unit][runs]") {
  CHECK(runs::pick_place_phase_label(1) == "a locate");
  CHECK(runs::pick_place_phase_label(3) == "c approach");
  CHECK(runs::pick_place_phase_label(7) == "g verify");
  CHECK(runs::pick_place_phase_label(0).empty());
  CHECK(runs::pick_place_phase_label(8).empty());
  CHECK(runs::pick_place_phase_number("grasp") == 4);
  CHECK(runs::pick_place_phase_number("Grasp") == 0);
  CHECK(runs::pick_place_phase_number("") == 0);

  auto r = runs::split_phase_reason("carry: part lost at 8.1 um from the target");
  REQUIRE(r);
  CHECK(r->first == "carry");
  CHECK(r->second == "part lost at 8.1 um from the target");
  // A reason that names no phase, or a phase without ": ", is not split.
  CHECK_FALSE(runs::split_phase_reason("cancelled by ops"));
  CHECK_FALSE(runs::split_phase_reason("image server: gone"));
  CHECK_FALSE(runs::split_phase_reason("grasp failed"));
}

TEST_CASE("placement.json read back, and refused when a field is missing", "[unit][runs]") {
  auto p = runs::placement_from_json(placement_json());
  REQUIRE(p);
  CHECK(p->dx_um == 19.93);
  CHECK(p->error_um == 0.14);
  CHECK(p->target_dx_um == 20.0);
  CHECK(runs::to_json(*p) == placement_json());
  CHECK(runs::placement_text(*p) ==
        "part moved (19.93, 0.12) um, at 0.30 deg; target (20, 0) um: off by 0.14 um, 0.30 deg");

  auto missing = placement_json();
  missing.erase("angle_error_deg");
  CHECK_FALSE(runs::placement_from_json(missing));
  auto text = placement_json();
  text["error_um"] = "0.14";
  CHECK_FALSE(runs::placement_from_json(text));
  CHECK_FALSE(runs::placement_from_json(nlohmann::json::array()));

  const auto dir = fresh_dir("read");
  auto none = runs::read_placement(dir);
  REQUIRE_FALSE(none);
  CHECK(none.error().code == core::make_error_code(core::Errc::not_found));
  { std::ofstream(dir / "placement.json") << missing.dump(); }
  auto bad = runs::read_placement(dir);
  REQUIRE_FALSE(bad);
  CHECK(bad.error().code == core::make_error_code(core::Errc::invalid_argument));
  CHECK(bad.error().message().find("placement.json") != std::string::npos);
  { std::ofstream(dir / "placement.json") << "{not json"; }
  CHECK_FALSE(runs::read_placement(dir));
  { std::ofstream(dir / "placement.json") << placement_json().dump(); }
  auto good = runs::read_placement(dir);
  REQUIRE(good);
  CHECK(good->dy_um == 0.12);
  fs::remove_all(dir);
}

TEST_CASE("placement from result metrics needs all seven", "[unit][runs]") {
  std::map<std::string, double> m;
  const auto j = placement_json();
  for (const auto& [k, v] : j.items()) m[k] = v.get<double>();
  m["phase"] = 7;
  auto p = runs::placement_from_metrics(m);
  REQUIRE(p);
  CHECK(p->angle_deg == 0.3);
  m.erase("target_dy_um");
  CHECK_FALSE(runs::placement_from_metrics(m));
}
