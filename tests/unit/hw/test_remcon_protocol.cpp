// RemCon32 framing and parsing (pure), and the driver against a scripted line.
#include <catch2/catch.hpp>

#include "semservo/hw/remcon_column.hpp"
#include "semservo/hw/remcon_protocol.hpp"
#include "semservo/hw/stub_serial_line.hpp"

using namespace semservo;
namespace remcon = semservo::hw::remcon;
using remcon::LineKind;

TEST_CASE("RemCon32 reply lines are classified", "[unit][remcon]") {
  CHECK(remcon::parse_line("@\r\n").kind == LineKind::accepted);
  CHECK(remcon::parse_line("\n@").kind == LineKind::accepted);  // LF left over from CR LF
  CHECK(remcon::parse_line("#").kind == LineKind::invalid);
  CHECK(remcon::parse_line("").kind == LineKind::empty);
  CHECK(remcon::parse_line("\n").kind == LineKind::empty);
  auto v = remcon::parse_line(">65.60162 64.75846 38.91104 0.0\r");
  CHECK(v.kind == LineKind::value);
  CHECK(v.text == "65.60162 64.75846 38.91104 0.0");
  CHECK(remcon::parse_line(">").kind == LineKind::value);  // a setter's empty result
  auto e = remcon::parse_line("*603");
  CHECK(e.kind == LineKind::error);
  CHECK(e.code == 603);
  CHECK(remcon::parse_line("*6x3").kind == LineKind::garbled);
  CHECK(remcon::parse_line("*").kind == LineKind::garbled);
  CHECK(remcon::parse_line("\x7f?@!garbled").kind == LineKind::garbled);
  CHECK(remcon::parse_line(">1.0 \xfe").kind == LineKind::garbled);
  CHECK(remcon::parse_line("MAG 100").kind == LineKind::garbled);  // an echo is not a reply
}

TEST_CASE("RemCon32 numbers go out as %g and come back as space-separated decimals",
          "[unit][remcon]") {
  CHECK(remcon::format_number(5.5) == "5.5");  // never truncated to an integer (MAG 5.5)
  CHECK(remcon::format_number(100) == "100");
  CHECK(remcon::format_number(2.5e-10) == "2.5e-10");
  CHECK(remcon::format_number(123456.7) == "123456.7");
  auto n = remcon::parse_numbers("65.60162 64.75846  -1e-3");
  REQUIRE(n);
  REQUIRE(n->size() == 3);
  CHECK((*n)[2] == Approx(-1e-3));
  CHECK_FALSE(remcon::parse_numbers(""));
  CHECK_FALSE(remcon::parse_numbers("1.0 abc"));
  CHECK_FALSE(remcon::parse_numbers("nan"));
}

TEST_CASE("RemCon32 error codes have their manual meaning and an error kind", "[unit][remcon]") {
  CHECK(remcon::error_meaning(600) == "unknown command");
  CHECK(remcon::error_meaning(603) == "parameter out of range");
  CHECK(remcon::error_meaning(617) == "command too long");
  for (int code : {606, 607, 608, 609, 610, 612}) CHECK(remcon::error_meaning(code).empty());
  CHECK(remcon::error_errc(603) == core::Errc::out_of_range);
  CHECK(remcon::error_errc(604) == core::Errc::timeout);
  CHECK(remcon::error_errc(614) == core::Errc::unimplemented);
  CHECK(remcon::error_errc(616) == core::Errc::failed_precondition);
}

namespace {

/// A scripted SEM on a StubSerialLine: `@` then `>value` for queries, `@` `>` for setters.
std::unique_ptr<hw::StubSerialLine> scripted_sem(bool answer_null_command = false) {
  auto line = std::make_unique<hw::StubSerialLine>();
  line->reply_terminator = "\r\n";
  line->responder = [answer_null_command](const std::string& req) -> std::optional<std::string> {
    std::string r = req;
    std::erase(r, '\n');
    if (r.empty()) return std::nullopt;
    // A SEM that answers the null command late: its `@` `>` arrive just before VER?'s reply.
    if (r == "VER?")
      return answer_null_command ? "@\r\n>\r\n@\r\n>SmartSEM V05.06" : "@\r\n>SmartSEM V05.06";
    if (r == "MAG?") return "@\r\n>2500";
    return "@\r\n>";
  };
  return line;
}

}  // namespace

TEST_CASE("RemCon32 line ends: CR LF for Zeiss, CR alone for Point Electronic", "[unit][remcon]") {
  for (bool pe : {false, true}) {
    auto line = scripted_sem();
    auto* raw = line.get();
    hw::RemconColumn col(std::move(line),
                         pe ? hw::RemconOptions::point_electronic() : hw::RemconOptions{});
    REQUIRE_FALSE(col.connect());
    CHECK(col.version() == "SmartSEM V05.06");
    REQUIRE_FALSE(col.set("magnification", 12.5));
    // The stub splits on CR: with CR LF the LF opens the next request.
    const auto& reqs = raw->requests;
    REQUIRE(reqs.size() >= 3);
    CHECK(reqs.back() == (pe ? "MAG 12.5" : "\nMAG 12.5"));
    for (const auto& r : reqs)
      CHECK((r.find('\n') != std::string::npos) == (!pe && &r != &reqs[0]));
    CHECK(col.name().find(pe ? "Point Electronic" : "RemCon32") != std::string::npos);
  }
}

TEST_CASE("RemCon32 refuses bad names and values before sending anything", "[unit][remcon]") {
  auto line = scripted_sem();
  auto* raw = line.get();
  hw::RemconColumn col(std::move(line));
  REQUIRE_FALSE(col.connect());
  const auto sent = raw->requests.size();
  auto st = col.set("magnification", 5);  // semservo's range starts at 10
  CHECK(st.code == make_error_code(core::Errc::out_of_range));
  CHECK(st.message().find("magnification") != std::string::npos);
  st = col.set("dwell_ns", 100);
  CHECK(st.code == make_error_code(core::Errc::not_found));
  CHECK(st.message().find("'dwell_ns' is not a column parameter") != std::string::npos);
  st = col.set("aperture_um", 40);
  CHECK(st.code == make_error_code(core::Errc::out_of_range));
  CHECK(st.message().find("30, 50, 70, 100") != std::string::npos);
  st = col.set("blanked", 0.5);
  CHECK(st.message().find("0 or 1") != std::string::npos);
  CHECK(raw->requests.size() == sent);
}

TEST_CASE("RemCon32 column specs name the transport", "[unit][remcon]") {
  auto s = hw::make_remcon_column("remcon:/dev/ttyS0");
  REQUIRE(s);
  CHECK(s.value()->name() == "RemCon32 on /dev/ttyS0");
  auto t = hw::make_remcon_column("remcon-tcp:sem-pc.lab:4001");
  REQUIRE(t);
  CHECK(t.value()->name() == "RemCon32 on tcp:sem-pc.lab:4001");
  for (const char* bad : {"remcon:", "remcon-tcp:host", "remcon-tcp:host:0", "remcon-tcp::12",
                          "remcon-tcp:host:99999", "serial:/dev/ttyS0"}) {
    auto r = hw::make_remcon_column(bad);
    INFO(bad);
    REQUIRE_FALSE(r);
    CHECK(r.error().message().find("remcon-tcp:HOST:PORT") != std::string::npos);
  }
  auto never = hw::make_remcon_column("remcon:/dev/ttyS0");
  REQUIRE(never);
  auto got = never.value()->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(got.error().message().find("not connected") != std::string::npos);
}

TEST_CASE("RemCon32 handshake: whatever the null command draws is not taken for VER?'s answer",
          "[unit][remcon]") {
  for (bool answered : {false, true}) {
    hw::RemconColumn col(scripted_sem(answered));
    auto st = col.connect();
    INFO(st.message());
    REQUIRE_FALSE(st);
    CHECK(col.version() == "SmartSEM V05.06");
    CHECK(col.get("magnification").value() == 2500);
  }
}
