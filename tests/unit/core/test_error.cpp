#include <catch2/catch.hpp>

#include "semservo/core/error.hpp"

using namespace semservo::core;

TEST_CASE("errors carry a category, a code and a reason", "[unit][core]") {
  Error e(Errc::timeout, "NV40/3 on /dev/pts/3: no reply to 'rk,0' within 200 ms");
  CHECK(static_cast<bool>(e));
  CHECK(e.code == make_error_code(Errc::timeout));
  CHECK(std::string(e.code.category().name()) == "semservo");
  CHECK(e.message().find("rk,0") != std::string::npos);
  CHECK_FALSE(static_cast<bool>(Error{}));
}

TEST_CASE("Result holds a value or an error", "[unit][core]") {
  Result<int> good(42);
  REQUIRE(good.ok());
  CHECK(*good == 42);
  Result<int> bad(Error(Errc::not_found, "no such parameter 'foo'"));
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.error().reason == "no such parameter 'foo'");
}
