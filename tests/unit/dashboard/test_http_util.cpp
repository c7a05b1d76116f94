#include <catch2/catch.hpp>

#include "semservo/dashboard/http_util.hpp"

using namespace semservo::dashboard;

TEST_CASE("dashboard http: the session cookie is found among others", "[unit][dashboard]") {
  CHECK(cookie_value("semservo_session=abc", "semservo_session") == "abc");
  CHECK(cookie_value("a=1; semservo_session=abc; b=2", "semservo_session") == "abc");
  CHECK(cookie_value("a=1;semservo_session=abc", "semservo_session") == "abc");
  CHECK(cookie_value("  semservo_session = abc ;", "semservo_session") == "abc");
  CHECK(cookie_value("semservo_session=\"abc\"", "semservo_session") == "abc");
  CHECK(cookie_value("x=a=b; semservo_session=c=d", "semservo_session") == "c=d");
}

TEST_CASE("dashboard http: a missing or malformed cookie is empty", "[unit][dashboard]") {
  CHECK(cookie_value("", "semservo_session").empty());
  CHECK(cookie_value("other=1", "semservo_session").empty());
  CHECK(cookie_value("semservo_sessionx=1; xsemservo_session=2", "semservo_session").empty());
  CHECK(cookie_value("semservo_session", "semservo_session").empty());
  CHECK(cookie_value(";;; ; =; semservo_session=", "semservo_session").empty());
  // Garbage before the cookie does not hide it.
  CHECK(cookie_value("junk; ;=x; semservo_session=ok", "semservo_session") == "ok");
}

TEST_CASE("dashboard http: request targets split into a decoded path and query",
          "[unit][dashboard]") {
  auto t = parse_target("/api/status");
  REQUIRE(t);
  CHECK(t->path == "/api/status");
  CHECK(t->params.empty());
  t = parse_target("/my%20page.html?a=1&b=x%20y&flag");
  REQUIRE(t);
  CHECK(t->path == "/my page.html");
  REQUIRE(t->params.size() == 3);
  CHECK(t->params[0] == std::pair<std::string, std::string>{"a", "1"});
  CHECK(t->params[1] == std::pair<std::string, std::string>{"b", "x y"});
  CHECK(t->params[2].first == "flag");
  // An escaped dot-dot is still a dot-dot for the static files.
  t = parse_target("/%2e%2e/secret");
  REQUIRE(t);
  CHECK(t->path == "/../secret");
  CHECK(static_file("/nonexistent", t->path).status == http::status::bad_request);
  CHECK_FALSE(parse_target("http://elsewhere/"));  // absolute-form is not origin-form
  CHECK_FALSE(parse_target("api/status"));
  CHECK_FALSE(parse_target("/a b"));
}

TEST_CASE("dashboard http: Origin and Host headers are read as URI parts", "[unit][dashboard]") {
  CHECK(origin_authority("http://127.0.0.1:7003") == "127.0.0.1:7003");
  CHECK(origin_authority("https://[::1]:8443") == "[::1]:8443");
  CHECK(origin_authority("null") == "null");
  CHECK(host_of("127.0.0.1:7003") == "127.0.0.1");
  CHECK(host_of("[::1]:7003") == "::1");
  CHECK(host_of("localhost") == "localhost");
  CHECK(is_loopback_host("localhost:7003"));
  CHECK(is_loopback_host("[::1]:7003"));
  CHECK(is_loopback_host("127.0.0.1"));
  CHECK_FALSE(is_loopback_host("127.0.0.1.evil.example:7003"));
  CHECK_FALSE(is_loopback_host("evil.example"));
  CHECK_FALSE(is_loopback_host(""));
}

TEST_CASE("dashboard http: semservo errors map to HTTP statuses", "[unit][dashboard]") {
  using semservo::core::Errc;
  using semservo::core::Error;
  CHECK(http_status_of(Error(Errc::invalid_argument, "")) == http::status::bad_request);
  CHECK(http_status_of(Error(Errc::busy, "")) == http::status::conflict);
  CHECK(http_status_of(Error(Errc::unavailable, "")) == http::status::service_unavailable);
  CHECK(http_status_of(Error(std::make_error_code(std::errc::io_error), "")) ==
        http::status::internal_server_error);
}
