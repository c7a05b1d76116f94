// The simulator's intrinsic astigmatism: defaults unchanged, the model's dependence on time, WD
// and kV, the preset, and the truth's best stigmators against the frames themselves.
#include <catch2/catch.hpp>
#include <cmath>
#include <cstdint>
#include <nlohmann/json.hpp>

#include "sim_test_util.hpp"

using namespace semservo;
using simtest::acquire;
using simtest::quiet;

namespace {
std::uint64_t fnv(const cv::Mat& m, std::uint64_t h) {
  for (int r = 0; r < m.rows; ++r) {
    const unsigned char* p = m.ptr<unsigned char>(r);
    for (std::size_t i = 0; i < m.cols * m.elemSize(); ++i) h = (h ^ p[i]) * 1099511628211ull;
  }
  return h;
}
/// Two frames at the defaults, one with the stigmators at 60 / -60 %, one at 5 kV, step 840.
std::uint64_t default_frames_hash(const sim::WorldConfig& c) {
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("width", 128));
  REQUIRE_FALSE(w.set_param("height", 128));
  std::uint64_t h = 1469598103934665603ull;
  for (int i = 0; i < 2; ++i) h = fnv(acquire(w), h);
  REQUIRE_FALSE(w.set_param("stigmator_x", 60));
  REQUIRE_FALSE(w.set_param("stigmator_y", -60));
  h = fnv(acquire(w), h);
  REQUIRE_FALSE(w.set_param("beam_kv", 5));
  REQUIRE_FALSE(w.set_param("focus_step", 840));
  return fnv(acquire(w), h);
}
double nv(sim::World& w) { return simtest::normalized_variance(simtest::to_float(acquire(w))); }
}  // namespace

// The hash was taken with the simulator before the astigmatism model (commit 13f57a4, the same
// program against that build): without configured astigmatism the frames are bit for bit the
// same, whatever the drift, growth and exponents of the model.
TEST_CASE("without astigmatism the frames are those of the simulator before the model",
          "[unit][sim][astigmatism]") {
  sim::WorldConfig c;
  CHECK(default_frames_hash(c) == 0xd5d8c442672d9cd9ull);
  c.astig_drift_deg_per_h = 500;
  c.astig_growth_per_h = 3;
  c.astig_wd_exponent = 2;
  c.astig_kv_exponent = -1;
  CHECK(default_frames_hash(c) == 0xd5d8c442672d9cd9ull);
  sim::World w(sim::WorldConfig{});
  const sim::Truth t = w.truth();
  CHECK(t.best_stigmator_x == 0);
  CHECK(t.best_stigmator_y == 0);
  CHECK(t.residual_astig_um == 0);
}

TEST_CASE("astigmatism as magnitude and angle, and its drift, WD and kV dependence",
          "[unit][sim][astigmatism]") {
  auto c = quiet("gold_on_carbon");
  c.astig_um = 100;
  c.astig_angle_deg = 30;  // components 100 (cos 60, sin 60)
  c.astig_drift_deg_per_h = 0;
  c.astig_growth_per_h = 0;
  c.stigmator_um_per_pct = 4;
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("wd_mm", 10));
  sim::Truth t = w.truth();
  CHECK(t.astig_um[0] == Approx(50).margin(1e-9));
  CHECK(t.astig_um[1] == Approx(100 * std::sqrt(3) / 2).margin(1e-9));
  CHECK(t.best_stigmator_x == Approx(12.5).margin(1e-9));
  CHECK(t.best_stigmator_y == Approx(25 * std::sqrt(3) / 2).margin(1e-9));
  // Split ~ WD of the lens setting in force (exponent 1; after the lens play) and ~ 1/kV.
  REQUIRE_FALSE(w.set_param("wd_mm", 8));
  t = w.truth();
  CHECK(t.focal_plane_wd_mm == Approx(8).margin(0.05));
  CHECK(t.astig_um[0] == Approx(50 * t.focal_plane_wd_mm / 10).margin(1e-9));
  REQUIRE_FALSE(w.set_param("wd_mm", 10));
  REQUIRE_FALSE(w.set_param("beam_kv", 30));
  t = w.truth();
  const double s10 = t.focal_plane_wd_mm / 10;
  CHECK(t.astig_um[0] == Approx(25 * s10).margin(1e-9));
  REQUIRE_FALSE(w.set_param("beam_kv", 15));
  // The residual of the last frame: intrinsic minus the stigmators' correction.
  REQUIRE_FALSE(w.set_param("stigmator_x", 2.5));
  REQUIRE_FALSE(w.set_param("stigmator_y", 0));
  (void)acquire(w);
  t = w.truth();
  const double ay = 100 * std::sqrt(3) / 2 * s10;
  CHECK(t.residual_astig_xy_um[0] == Approx(50 * s10 - 10).margin(1e-6));
  CHECK(t.residual_astig_xy_um[1] == Approx(ay).margin(1e-6));
  CHECK(t.residual_astig_pct == Approx(std::hypot(50 * s10 - 10, ay) / 4).epsilon(1e-9));
  CHECK(t.best_stigmator_x == Approx(12.5 * s10).margin(1e-6));
  const auto j = nlohmann::json::parse(w.truth_json());
  CHECK(j.at("best_stigmator_x").get<double>() == Approx(t.best_stigmator_x).margin(1e-9));
  CHECK(j.contains("best_stigmator_y"));
  CHECK(j.at("residual_astig_um").get<double>() == Approx(t.residual_astig_um));

  // Drift: the line foci turn by 90 deg/h and the split grows 10 %/h; after 1 h the angle is
  // 30 + 90 = 120 deg and the magnitude 110 um.
  auto d = c;
  d.astig_drift_deg_per_h = 90;
  d.astig_growth_per_h = 0.1;
  sim::World wd(d);
  REQUIRE_FALSE(wd.set_param("wd_mm", 10));
  wd.advance_time_s(3600);
  t = wd.truth();
  CHECK(std::hypot(t.astig_um[0], t.astig_um[1]) == Approx(110).epsilon(1e-9));
  CHECK(0.5 * std::atan2(t.astig_um[1], t.astig_um[0]) * 180 / M_PI ==
        Approx(120 - 180).margin(1e-6));
}

TEST_CASE("the truth's best stigmators give the sharpest frame", "[unit][sim][astigmatism]") {
  auto c = quiet("gold_on_carbon");
  c.apply_astigmatism_preset("visible_10kx");
  c.shot_noise = false;
  sim::World w(c);
  REQUIRE_FALSE(w.set_param("width", 256));
  REQUIRE_FALSE(w.set_param("height", 256));
  REQUIRE_FALSE(w.set_param("wd_mm", w.truth().wd_mm));
  const double s_off = nv(w);  // stigmators at 0: visibly smeared at 10,000x
  const sim::Truth t = w.truth();
  CHECK(t.residual_astig_pct > 25);
  REQUIRE_FALSE(w.set_param("stigmator_x", t.best_stigmator_x));
  REQUIRE_FALSE(w.set_param("stigmator_y", t.best_stigmator_y));
  const double s_best = nv(w);
  CHECK(w.truth().residual_astig_um < 1e-6);
  CHECK(s_best > 1.5 * s_off);
  for (auto [dx, dy] : {std::pair{5.0, 0.0}, {-5.0, 0.0}, {0.0, 5.0}, {0.0, -5.0}}) {
    REQUIRE_FALSE(w.set_param("stigmator_x", t.best_stigmator_x + dx));
    REQUIRE_FALSE(w.set_param("stigmator_y", t.best_stigmator_y + dy));
    CAPTURE(dx, dy);
    CHECK(nv(w) < s_best);
  }
}

TEST_CASE("astigmatism keys: preset, ranges and TOML", "[unit][sim][astigmatism]") {
  auto r =
      sim::WorldConfig::from_toml_string("astigmatism = \"visible_10kx\"\nastig_angle_deg = -20\n");
  REQUIRE(r.ok());
  CHECK(r->astig_um == 150);
  CHECK(r->astig_angle_deg == -20);  // explicit keys after the preset
  CHECK(r->stigmator_um_per_pct == 5);
  auto bad = sim::WorldConfig::from_toml_string("astigmatism = \"round\"\n");
  REQUIRE_FALSE(bad.ok());
  CHECK_THAT(bad.error().message(), Catch::Contains("visible_10kx"));
  auto neg = sim::WorldConfig::from_toml_string("astig_um = -3\n");
  REQUIRE_FALSE(neg.ok());
  CHECK_THAT(neg.error().message(), Catch::Contains("astig_um"));
  sim::WorldConfig c;
  CHECK_THROWS_AS(c.apply_astigmatism_preset("x"), std::invalid_argument);
}
