// Autofocus laws against the synthetic focus model (known best focus step).
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <string>
#include <vector>

#include <catch2/catch.hpp>

#include "semservo/control/autofocus.hpp"
#include "semservo/core/focus_curve.hpp"
#include "synthetic_focus.hpp"

using namespace semservo;
using control::AutofocusStatus;

namespace {

/// A stand-in focus curve while the tests stay independent of the simulator: linear in the step.
double linear_wd_mm(double f) { return std::clamp(50.0 - 49.0 * (f - 573.0) / 645.0, 1.0, 50.0); }

control::AutofocusCommonOptions common() {
  control::AutofocusCommonOptions c;
  c.wd_mm_of_step = linear_wd_mm;
  return c;
}

std::string dump(const control::AutofocusLaw& law) {
  std::string out;
  for (const auto& h : law.history())
    out += std::to_string(h.focus_step) + ":" + std::to_string(h.sharpness) + " ";
  return out;
}

/// The synthetic blur is symmetric in steps (not in 1/WD as in the simulator).
control::BracketFitOptions fit_options() {
  control::BracketFitOptions o;
  o.vertex_in_inverse_wd = false;
  return o;
}

int median(std::vector<int> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace

// Budget: 15 frames, and up to 4 more when the closest pairs leave the centre uncertain.
TEST_CASE("bracket fit finds the best focus within one step in a median of 15 frames",
          "[unit][focus]") {
  std::vector<int> frames;
  const double px_per_step = GENERATE(0.35, 1.0);
  for (int best : {600, 742, 905, 1060, 1190}) {
    test::SyntheticFocus scene(best, px_per_step, 6.0, 100 + best);
    control::BracketFitAutofocus law(common(), fit_options());
    const auto r = control::run_autofocus(law, scene.probe(1.5));
    INFO("best " << best << " px/step " << px_per_step << " got " << r.focus_step << " in "
                 << r.frames << " frames: " << r.reason << "\n"
                 << dump(law));
    REQUIRE(r.status == AutofocusStatus::converged);
    CHECK(std::abs(r.focus_step - best) <= 1);
    CHECK(r.frames <= 19);
    CHECK(r.confidence > 0.5);
    CHECK(r.wd_mm == Approx(linear_wd_mm(r.focus_step)));
    frames.push_back(r.frames);
  }
  CHECK(median(frames) <= 15);
}

TEST_CASE("thesis visual-servo law reaches the peak with fewer frames than the search baseline",
          "[unit][focus]") {
  for (int best : {760, 1010}) {
    test::SyntheticFocus scene_a(best, 0.1, 4.0, 7 + best), scene_b(best, 0.1, 4.0, 7 + best);
    control::VisualServoAutofocus servo(common());
    control::SearchAutofocus search(common());
    const auto rs = control::run_autofocus(servo, scene_a.probe());
    const auto rb = control::run_autofocus(search, scene_b.probe());
    INFO("best " << best << ": servo " << rs.focus_step << " in " << rs.frames << " (" << rs.reason
                 << "), search " << rb.focus_step << " in " << rb.frames);
    REQUIRE(rs.status == AutofocusStatus::converged);
    REQUIRE(rb.status == AutofocusStatus::converged);
    CHECK(std::abs(rb.focus_step - best) <= 1);  // the reference method scans every step last
    // The thesis law stops at the first drop of sharpness after its last gain-sized step, so
    // its error is bounded by that step, alpha (S0/S)^2 at the peak.
    const auto& tr = servo.trace();
    CHECK(std::abs(rs.focus_step - best) <=
          std::abs(tr[tr.size() - 1].focus_step - tr[tr.size() - 2].focus_step) + 2);
    CHECK(rs.frames < rb.frames);
    CHECK(servo.trace().size() == static_cast<std::size_t>(rs.frames));
  }
}

TEST_CASE("search baseline narrows its interval pass by pass", "[unit][focus]") {
  test::SyntheticFocus scene(900, 0.5, 3.0, 5);
  control::SearchAutofocus law(common());
  const auto r = control::run_autofocus(law, scene.probe());
  REQUIRE(r.status == AutofocusStatus::converged);
  CHECK(std::abs(r.focus_step - 900) <= 1);
  // pass 1: (1218-573)/50 + 1 = 14 frames, pass 2 about 262/20 + 1, pass 3 about 202 frames / 1
  CHECK(r.frames > 60);
  CHECK(r.frames < 260);
}

TEST_CASE("every law refuses a blank field with a reason", "[unit][focus]") {
  for (auto method : {control::AutofocusMethod::visual_servo, control::AutofocusMethod::search,
                      control::AutofocusMethod::bracket_fit}) {
    auto scene = test::SyntheticFocus::blank(5.0, 3);
    auto law = control::make_autofocus_law(method, common());
    const auto r = control::run_autofocus(*law, scene.probe());
    INFO(control::to_string(method) << ": " << r.reason);
    CHECK(r.status == AutofocusStatus::failed);
    CHECK(r.reason.find("no signal") != std::string::npos);
    CHECK(r.focus_step == -1);
  }
}

TEST_CASE("bracket fit refuses a flat score even when the SNR gate passes", "[unit][focus]") {
  control::AutofocusCommonOptions c = common();
  c.snr_floor_db = -100;
  control::BracketFitAutofocus law(c, fit_options());
  const auto r = control::run_autofocus(law, [](int step, control::ScanMode) {
    return control::FocusSample{step, 10.0 + 1e-4 * (step % 3), 20.0};
  });
  CHECK(r.status == AutofocusStatus::failed);
  CHECK(r.reason.find("no sharpness peak") != std::string::npos);
}

TEST_CASE("bracket fit stays within two steps with three times the noise", "[unit][focus]") {
  for (int best : {650, 1100}) {
    test::SyntheticFocus scene(best, 0.5, 18.0, 31 + best);
    control::BracketFitAutofocus law(common(), fit_options());
    const auto r = control::run_autofocus(law, scene.probe());
    INFO("best " << best << " got " << r.focus_step << " in " << r.frames << ": " << r.reason
                 << "\n"
                 << dump(law));
    REQUIRE(r.status == AutofocusStatus::converged);
    CHECK(std::abs(r.focus_step - best) <= 2);
    CHECK(r.frames <= 19);
  }
}

TEST_CASE("any sharpness function can drive the bracket fit", "[unit][focus]") {
  for (auto f : {vision::SharpnessFunction::brenner, vision::SharpnessFunction::tenengrad,
                 vision::SharpnessFunction::variance}) {
    test::SyntheticFocus scene(880, 0.5, 5.0, 77);
    control::BracketFitAutofocus law(common(), fit_options());
    const auto r = control::run_autofocus(law, scene.probe(1.0, f));
    INFO(vision::to_string(f) << " got " << r.focus_step << ": " << r.reason);
    REQUIRE(r.status == AutofocusStatus::converged);
    CHECK(std::abs(r.focus_step - 880) <= 2);
  }
}

TEST_CASE("the peak model recovers a noiseless Lorentzian exactly", "[unit][focus]") {
  std::vector<control::FocusSample> s;
  for (int f : {600, 700, 800, 900, 1000, 1100, 1200, 930, 950})
    s.push_back({f, 3.0 + 20.0 / (1 + std::pow((f - 941.3) / 17.0, 2)), 20});
  const auto m = control::BracketFitAutofocus::fit_peak_model(s, 573, 1218, 1e-4);
  REQUIRE(m.ok);
  CHECK(m.f0 == Approx(941.3).margin(0.01));
  CHECK(m.w == Approx(17.0).epsilon(0.01));
  CHECK(m.b == Approx(3.0).epsilon(0.01));
}

TEST_CASE("autofocus laws validate their inputs", "[unit][focus]") {
  control::AutofocusCommonOptions bad = common();
  bad.min_step = 900;
  bad.max_step = 800;
  CHECK_THROWS_AS(control::SearchAutofocus(bad), std::invalid_argument);
  control::AutofocusCommonOptions no_curve;
  CHECK_THROWS_AS(control::VisualServoAutofocus(no_curve), std::invalid_argument);
  control::BracketFitAutofocus law(common(), fit_options());
  (void)law.next();
  CHECK_THROWS_AS(law.observe(700, std::nan(""), 10), std::invalid_argument);
  CHECK_THROWS_AS(law.observe(5000, 1.0, 10), std::invalid_argument);
  CHECK(control::parse_autofocus_method("servo") == control::AutofocusMethod::visual_servo);
  CHECK_FALSE(control::parse_autofocus_method("magic").has_value());
}

// A law must end within its frame budget whatever the scores do: noisy or ragged scores once
// sent the triples round a cycle of known frames without asking for a new one (a hang).
TEST_CASE("bracket fit ends within its frame budget on ragged and random scores", "[unit][focus]") {
  const auto c = common();
  for (unsigned seed = 1; seed <= 300; ++seed) {
    const bool inverse_wd = seed % 2 == 0;
    control::BracketFitOptions o;
    o.vertex_in_inverse_wd = inverse_wd;
    control::BracketFitAutofocus law(c, o);
    unsigned state = seed * 2654435761u;
    auto uniform = [&] {
      state = state * 1664525u + 1013904223u;
      return (state >> 8) / double(1u << 24);
    };
    // A broad peak at a random step with 0-20 % multiplicative noise, or a sawtooth.
    const double peak = 600 + 600 * uniform(), noise = 0.2 * uniform();
    const bool saw = seed % 3 == 0;
    int probes = 0;
    const auto r = control::run_autofocus(law, [&](int f, control::ScanMode) {
      ++probes;
      REQUIRE(probes <= 40);  // far beyond any budget: the law ran away
      const double base = saw ? 10 + (f % 37) : 10 + 20 / (1 + std::pow((f - peak) / 40, 2));
      return control::FocusSample{f, base * (1 + noise * (uniform() - 0.5)), 10};
    });
    INFO("seed " << seed << ": " << r.reason << "\n" << dump(law));
    CHECK(r.status != AutofocusStatus::running);
    CHECK(r.frames <= o.max_frames + o.coarse_points + 1 + o.extra_frames);
    if (r.status == AutofocusStatus::converged) {
      CHECK(r.focus_step >= c.min_step);
      CHECK(r.focus_step <= c.max_step);
    }
  }
}

namespace {
/// A noise-free probe: S(F) of a Gaussian peak on a floor.
control::FocusProbe exact_probe(double best, double width, double floor = 1.0) {
  return [=](int f, control::ScanMode) {
    const double u = (f - best) / width;
    return control::FocusSample{f, floor + 9.0 * std::exp(-u * u), 30.0};
  };
}
}  // namespace

TEST_CASE("the thesis law as written follows algorithm 1 step by step", "[unit][focus]") {
  const double best = 700, width = 20;
  control::ThesisServoOptions o;
  o.alpha = 20;
  control::ThesisServoAutofocus law(common(), o);
  const auto probe = exact_probe(best, width);
  const auto r = control::run_autofocus(law, probe);
  INFO(dump(law) << r.reason);
  REQUIRE(r.status == AutofocusStatus::converged);
  const auto& h = law.history();
  REQUIRE(h.size() >= 4);
  // Lines 2 and 6: S0 at the start step (the range's low end), then one step up.
  CHECK(h[0].focus_step == 573);
  CHECK(h[1].focus_step == 574);
  // Recompute every later step from eq. 4.18-4.23 with the listing's F_prev.
  const double s0 = h[0].sharpness;
  double f_prev = 573, dir = 1;
  for (std::size_t i = 1; i + 1 < h.size(); ++i) {
    const double ds = h[i].sharpness - h[i - 1].sharpness;
    const int df = h[i].focus_step - h[i - 1].focus_step;
    if (df != 0 && ds != 0) dir = ds * df > 0 ? 1 : -1;  // a repeated step keeps the direction
    const double ratio = s0 / h[i].sharpness;
    const double lambda = ratio < 1 ? o.alpha * ratio * ratio : o.alpha;
    const double z = linear_wd_mm(h[i].focus_step);
    const double t2 = df == 0 ? 0 : ds / (z - linear_wd_mm(h[i - 1].focus_step)) * (-1.0 / z);
    CHECK(t2 >= o.stop_limit);  // the law went on
    f_prev = f_prev + lambda * dir + t2;
    CHECK(h[i + 1].focus_step == std::lround(f_prev));
  }
  // Lines 13-15: it stops at the first frame whose T2 falls below -0.001, the first one past
  // the peak, and returns that frame's step, not the sharper one before it.
  const auto& last = h.back();
  const auto& prev = h[h.size() - 2];
  CHECK(last.sharpness < prev.sharpness);
  CHECK(last.focus_step > best);
  CHECK(r.focus_step == last.focus_step);
  CHECK(law.trace().size() == h.size());
}

TEST_CASE("the thesis law as written has none of the refined law's safeguards", "[unit][focus]") {
  SECTION("a first step that lowers the score stops it at once") {
    // Falling from the start (peak below the range): S(574) < S(573) while Z falls, so T2 < 0
    // on the first pair.
    control::ThesisServoAutofocus law(common());
    const auto r = control::run_autofocus(law, exact_probe(540, 30));
    CHECK(r.status == AutofocusStatus::converged);
    CHECK(r.frames == 2);
    CHECK(r.focus_step == 574);
    // The refined law, with its minimum gain before stopping, does not stop there.
    control::VisualServoAutofocus refined(common());
    const auto rr = control::run_autofocus(refined, exact_probe(540, 30));
    CHECK(rr.frames > 2);
  }
  SECTION("a large gain overshoots the peak by a stride") {
    control::ThesisServoAutofocus law(common());  // alpha 300 against a 60-step peak
    const auto r = control::run_autofocus(law, exact_probe(760, 60));
    REQUIRE(r.status == AutofocusStatus::converged);
    CHECK(std::abs(r.focus_step - 760) > 20);
    control::VisualServoAutofocus refined(common());
    const auto rr = control::run_autofocus(refined, exact_probe(760, 60));
    CHECK(std::abs(rr.focus_step - 760) <= 1);
  }
  SECTION("driven to the end of the range it fails, reporting the sharpest frame") {
    // Rising all the way to the top end: T2 never goes negative.
    control::ThesisServoAutofocus law(common());
    const auto r = control::run_autofocus(law, exact_probe(5000, 2000));
    CHECK(r.status == AutofocusStatus::failed);
    CHECK(r.reason.find("end of the focus range") != std::string::npos);
    CHECK(r.focus_step == 1218);
  }
}

TEST_CASE("the thesis law as written validates its inputs", "[unit][focus]") {
  control::ThesisServoOptions o;
  o.alpha = 0;
  CHECK_THROWS_AS(control::ThesisServoAutofocus(common(), o), std::invalid_argument);
  o.alpha = 300;
  o.start_step = 1218;
  CHECK_THROWS_AS(control::ThesisServoAutofocus(common(), o), std::invalid_argument);
  control::AutofocusCommonOptions no_curve;
  CHECK_THROWS_AS(control::ThesisServoAutofocus(no_curve), std::invalid_argument);
  CHECK(control::parse_autofocus_method("thesis") == control::AutofocusMethod::thesis_servo);
  CHECK(control::to_string(control::AutofocusMethod::thesis_servo) == "thesis_servo");
}

// The scores of an external-scan autofocus run (seed 2, tests/integration/tasks_external_scan.cpp)
// that ended 8 steps off: the coarse frames put the first triple low (818), and the symmetric fit
// over the last frames found a "centre" at 855, beside frames that scored 2 to 4 times higher at
// 861-863. Replayed, then continued from a Lorentzian near those scores peaked at the true 862.6.
TEST_CASE("bracket fit refuses a centre of symmetry that sharper frames contradict",
          "[unit][focus]") {
  const std::vector<std::pair<int, double>> recorded = {
      {573, 2.1542},  {702, 2.4549}, {831, 2.8083}, {960, 2.2968}, {1089, 1.5608},
      {1218, 0.9404}, {818, 1.4892}, {786, 1.3612}, {850, 1.9782}, {838, 1.6919},
      {862, 10.1028}, {871, 2.3111}, {861, 7.9514}, {859, 4.0890}, {863, 15.3124}};
  constexpr double kTruth = 862.6;
  auto model = [](int f) { return 1.5 + 14.0 / (1 + std::pow((f - kTruth) / 1.5, 2)); };
  control::AutofocusCommonOptions c;
  const core::FocusCurve curve(10);  // the task's default curve_z0_mm
  c.wd_mm_of_step = [curve](double f) { return curve.wd_mm(f); };
  control::BracketFitAutofocus law(c);
  std::size_t i = 0;
  const auto r = control::run_autofocus(law, [&](int step, control::ScanMode) {
    if (i < recorded.size()) {
      INFO("frame " << i);
      REQUIRE(step == recorded[i].first);  // the replay follows the run
      return control::FocusSample{step, recorded[i++].second, 20.0};
    }
    return control::FocusSample{step, model(step), 20.0};
  });
  INFO("got " << r.focus_step << " in " << r.frames << " frames: " << r.reason << "\n"
              << dump(law));
  REQUIRE(r.status == AutofocusStatus::converged);
  CHECK(std::abs(r.focus_step - kTruth) <= 1);
}
