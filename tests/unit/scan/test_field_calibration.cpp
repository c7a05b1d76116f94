// The field calibration table: log-magnification interpolation between rows, flat outside,
// an exact TOML round trip, and file errors that name the row and the key.
#include <catch2/catch.hpp>
#include <cmath>
#include <fstream>

#include "semservo/scan/scan_plan.hpp"
#include "semservo_test/temp_dir.hpp"

using namespace semservo::scan;
using Catch::Matchers::Contains;

namespace {

constexpr const char* kTable = R"(
# rows in any order
[[row]]
magnification = 1000
centre_x_v = 0.1
centre_y_v = -0.2
half_x_v = 4.0
half_y_v = 3.0

[[row]]
magnification = 100
half_x_v = 5
half_y_v = 3.5

[[row]]
magnification = 10000
centre_x_v = 0.3
half_x_v = 2.0
half_y_v = -1.5
)";

FieldCalibration table() {
  auto c = FieldCalibration::from_toml_string(kTable);
  INFO((c.ok() ? std::string() : c.error().message()));
  REQUIRE(c.ok());
  return *c;
}

std::string refusal(const std::string& text) {
  auto c = FieldCalibration::from_toml_string(text);
  REQUIRE_FALSE(c.ok());
  return c.error().message();
}

bool same(const FieldVolts& a, const FieldVolts& b) {
  return a.centre_x_v == b.centre_x_v && a.centre_y_v == b.centre_y_v && a.half_x_v == b.half_x_v &&
         a.half_y_v == b.half_y_v;
}

}  // namespace

TEST_CASE("field calibration: rows sorted, exact at a row, log-mag between, flat outside",
          "[unit][scan]") {
  const FieldCalibration c = table();
  REQUIRE(c.rows.size() == 3);
  CHECK(c.rows[0].magnification == 100);
  CHECK(c.rows[2].magnification == 10000);
  CHECK(same(c.at(100), FieldVolts{0, 0, 5, 3.5}));  // centres default to 0
  CHECK(same(c.at(1000), FieldVolts{0.1, -0.2, 4, 3}));
  CHECK(same(c.at(10), c.at(100)));
  CHECK(same(c.at(1e-3), c.at(100)));
  CHECK(same(c.at(1e6), FieldVolts{0.3, 0, 2, -1.5}));
  // Between rows, linear in log(magnification): 316.2 is half way from 100 to 1000.
  const FieldVolts mid = c.at(std::sqrt(100.0 * 1000.0));
  CHECK(mid.half_x_v == Approx(4.5));
  CHECK(mid.half_y_v == Approx(3.25));
  CHECK(mid.centre_x_v == Approx(0.05));
  CHECK(mid.centre_y_v == Approx(-0.1));
  const FieldVolts q = c.at(1000 * std::pow(10.0, 0.25));  // a quarter of the way to 10000
  CHECK(q.half_x_v == Approx(4 - 0.25 * 2));
  CHECK(q.half_y_v == Approx(3 - 0.25 * 4.5));
  CHECK(q.centre_x_v == Approx(0.1 + 0.25 * 0.2));
  CHECK_THROWS_AS(c.at(0), std::invalid_argument);
  CHECK_THROWS_AS(c.at(-5), std::invalid_argument);
  CHECK_THROWS_AS(c.at(NAN), std::invalid_argument);
  CHECK_THROWS_AS(FieldCalibration{}.at(100), std::invalid_argument);
}

TEST_CASE("field calibration: uniform is flat everywhere", "[unit][scan]") {
  const FieldVolts v{0.5, -0.5, 4.85, 3.64};
  const FieldCalibration u = FieldCalibration::uniform(v);
  for (double m : {1e-2, 1.0, 50.0, 2e6}) CHECK(same(u.at(m), v));
}

TEST_CASE("field calibration: to_toml round-trips every value exactly", "[unit][scan]") {
  FieldCalibration c;
  c.rows = {{5, {0.1, 1.0 / 3, 4.85, -3.64}},
            {123.456789, {-1e-7, 2.0 / 7, 1e-3, 7.25}},
            {2e6, {std::nextafter(1.0, 2.0), -0.0, 9.999999999, 1.0 / 81}}};
  const std::string text = c.to_toml();
  auto back = FieldCalibration::from_toml_string(text);
  INFO(text);
  REQUIRE(back.ok());
  REQUIRE(back->rows.size() == 3);
  for (std::size_t i = 0; i < 3; ++i) {
    CHECK(back->rows[i].magnification == c.rows[i].magnification);
    CHECK(same(back->rows[i].volts, c.rows[i].volts));
  }
  CHECK(std::signbit(back->rows[2].volts.centre_y_v));  // -0.0 stays -0.0
  CHECK(back->to_toml() == text);
}

TEST_CASE("field calibration: file errors name the row and the key", "[unit][scan]") {
  const std::string row = "[[row]]\nmagnification = 100\nhalf_x_v = 4\nhalf_y_v = 4\n";
  CHECK_THAT(refusal(""), Contains("no [[row]]"));
  CHECK_THAT(refusal("row = 3\n"), Contains("no [[row]]"));
  CHECK_THAT(refusal("[[row]]\nmagnification = 100\nhalf_x_v = 4\n"),
             Contains("row 1") && Contains("'half_y_v' is missing"));
  CHECK_THAT(refusal(row + "[[row]]\nhalf_x_v = 4\nhalf_y_v = 4\n"),
             Contains("row 2") && Contains("'magnification' is missing"));
  CHECK_THAT(refusal(row + "[[row]]\nmagnification = 'big'\nhalf_x_v = 4\nhalf_y_v = 4\n"),
             Contains("row 2") && Contains("'magnification' must be a number"));
  CHECK_THAT(
      refusal(row + "[[row]]\nmagnification = 10\nhalf_x_v = 4\nhalf_y_v = 4\nhalf_z_v = 1\n"),
      Contains("row 2") && Contains("unknown key 'half_z_v'"));
  CHECK_THAT(refusal("[[row]]\nmagnification = -100\nhalf_x_v = 4\nhalf_y_v = 4\n"),
             Contains("row 1") && Contains("magnification -100 must be > 0"));
  CHECK_THAT(refusal("[[row]]\nmagnification = 100\nhalf_x_v = 0\nhalf_y_v = 4\n"),
             Contains("row 1") && Contains("must not be 0"));
  CHECK_THAT(refusal("[[row]]\nmagnification = 100\nhalf_x_v = nan\nhalf_y_v = 4\n"),
             Contains("row 1") && Contains("'half_x_v'") && Contains("not finite"));
  CHECK_THAT(refusal(row + row), Contains("two rows at magnification 100"));
  CHECK_THAT(refusal(row + "units = 'V'\n"), Contains("row 1") && Contains("unknown key 'units'"));
  CHECK_THAT(refusal("units = 'V'\n" + row), Contains("unknown top-level key 'units'"));
  CHECK_THAT(refusal("[[row]\nmagnification = 100\n"), Contains("TOML error at line 1"));
  CHECK_THAT(refusal("row = [1, 2]\n"), Contains("row 1 is not a table"));
  for (const std::string& bad : {std::string("[[row]]\nmagnification = 100\n"), std::string("")})
    CHECK_THAT(refusal(bad), Contains("field calibration"));
}

TEST_CASE("field calibration: files are read, and their errors name the path", "[unit][scan]") {
  semservo::test::TempDir dir("fieldcal");
  const std::string good = (dir.path / "cal.toml").string();
  std::ofstream(good) << kTable;
  auto c = FieldCalibration::from_toml_file(good);
  REQUIRE(c.ok());
  CHECK(same(c->at(1000), FieldVolts{0.1, -0.2, 4, 3}));
  const std::string bad = (dir.path / "bad.toml").string();
  std::ofstream(bad) << "[[row]]\nmagnification = 100\nhalf_x_v = 4\n";
  auto b = FieldCalibration::from_toml_file(bad);
  REQUIRE_FALSE(b.ok());
  CHECK_THAT(b.error().message(), Contains(bad) && Contains("row 1") && Contains("half_y_v"));
  auto missing = FieldCalibration::from_toml_file((dir.path / "none.toml").string());
  REQUIRE_FALSE(missing.ok());
  CHECK_THAT(missing.error().message(), Contains("none.toml") && Contains("cannot open"));
}
