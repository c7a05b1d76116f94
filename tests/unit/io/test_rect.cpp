#include <catch2/catch.hpp>

#include "semservo/io/rect.hpp"

using namespace semservo;

TEST_CASE("rectangles are read from x,y,w,h", "[unit][io]") {
  CHECK(*io::parse_rect("10,20,64,32") == cv::Rect(10, 20, 64, 32));
  CHECK(*io::parse_rect(" 1, 2 ,3,4 ") == cv::Rect(1, 2, 3, 4));
  CHECK(*io::parse_rect("+1,0,3,4") == cv::Rect(1, 0, 3, 4));
  CHECK(io::parse_rect("")->empty());  // the whole image
  CHECK(io::parse_rect("  ")->empty());
}

TEST_CASE("a rectangle that is not x,y,w,h is refused naming the text", "[unit][io]") {
  for (const char* bad : {"1,2,3", "1,2,3,4,5", "1,2,3,4,", ",1,2,3", "a,2,3,4", "1.5,2,3,4",
                          "1,2,3,4x", "1;2;3;4", "1,,3,4", "99999999999,0,1,1"}) {
    INFO(bad);
    auto r = io::parse_rect(bad, "--roi");
    REQUIRE_FALSE(r);
    CHECK(r.error().code == core::Errc::invalid_argument);
    CHECK(r.error().message() == std::string("--roi '") + bad + "' is not x,y,w,h in pixels");
  }
  for (const char* bad : {"-1,0,4,4", "0,-1,4,4", "0,0,0,4", "0,0,4,-4"}) {
    INFO(bad);
    auto r = io::parse_rect(bad, "anchor");
    REQUIRE_FALSE(r);
    CHECK(r.error().message() ==
          std::string("anchor '") + bad + "' is not x,y,w,h with x, y >= 0 and w, h > 0");
  }
}
