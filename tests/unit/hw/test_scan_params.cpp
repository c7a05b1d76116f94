#include <catch2/catch.hpp>

#include "semservo/hw/scan_controller.hpp"

using namespace semservo::hw;

TEST_CASE("every documented parameter has a spec", "[unit][hw]") {
  for (const char* n : {"magnification", "focus_step",
                        "wd_mm",         "dwell_ns",
                        "width",         "height",
                        "scan_x",        "scan_y",
                        "scan_w",        "scan_h",
                        "scan_step",     "line_repeat",
                        "frame_repeat",  "scan_rotation_deg",
                        "brightness",    "contrast",
                        "beam_kv",       "probe_current_pa",
                        "aperture_um",   "stigmator_x",
                        "stigmator_y"}) {
    INFO(n);
    CHECK(find_param_spec(n) != nullptr);
  }
  CHECK(find_param_spec("no_such_param") == nullptr);
}

TEST_CASE("out-of-range values name the parameter, the value and the range", "[unit][hw]") {
  auto st = validate_param(*find_param_spec("dwell_ns"), -5);
  REQUIRE(st);
  CHECK(st.reason.find("dwell_ns") != std::string::npos);
  CHECK(st.reason.find("-5") != std::string::npos);
  CHECK(st.reason.find("[50, 1000000]") != std::string::npos);
  CHECK(validate_param(*find_param_spec("aperture_um"), 40));
  CHECK_FALSE(validate_param(*find_param_spec("aperture_um"), 50));
  CHECK(validate_param(*find_param_spec("width"), 511.5));
  CHECK(validate_param(*find_param_spec("magnification"), std::nan("")));
  CHECK_FALSE(validate_param(*find_param_spec("magnification"), 10000));
}
