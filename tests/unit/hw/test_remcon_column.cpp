// The RemCon32 column driver against the fake SEM over real pseudo-terminal pairs: every
// parameter onto the plant and back, each error code, timeouts, garbled, dropped, duplicated and
// late replies, hang-up and reconnection, Point Electronic mode.
#include <catch2/catch.hpp>

#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <thread>

#include <fmt/format.h>

#include "semservo/hw/fake_remcon32.hpp"
#include "semservo/hw/remcon_column.hpp"
#include "semservo/hw/remcon_protocol.hpp"

using namespace semservo;
using namespace std::chrono_literals;
using Fault = hw::FakeRemcon32::LineFault;

namespace {

hw::FakeRemcon32::Options fast_fake() {
  hw::FakeRemcon32::Options o;
  o.reply_delay = 10ms;
  o.eht_ramp_kv_per_s = 20.0;
  o.edx_delay = 300ms;
  return o;
}

hw::RemconOptions fast_column() {
  hw::RemconOptions o;
  o.ack_timeout = 400ms;
  o.result_timeout = 1500ms;
  o.eht_poll_interval = 50ms;
  o.eht_settle_timeout = 5000ms;
  return o;
}

hw::SerialConfig remcon_serial() {
  hw::SerialConfig c;
  c.baud = 9600;
  c.flow = hw::FlowControl::none;
  return c;
}

struct Rig {
  std::shared_ptr<hw::InMemoryColumnPlant> plant = std::make_shared<hw::InMemoryColumnPlant>();
  std::unique_ptr<hw::FakeRemcon32> fake;
  std::unique_ptr<hw::RemconColumn> col;
  std::string link;

  explicit Rig(hw::FakeRemcon32::Options fo = fast_fake(), hw::RemconOptions co = fast_column(),
               bool linked = false) {
    fake = std::make_unique<hw::FakeRemcon32>(plant, fo);
    REQUIRE_FALSE(fake->start());
    std::string path = fake->device_path();
    if (linked) {
      link = (std::filesystem::temp_directory_path() /
              fmt::format("semservo-remcon-{}-{}", ::getpid(), static_cast<const void*>(this)))
                 .string();
      REQUIRE_FALSE(fake->link_at(link));
      path = link;
    }
    col = std::make_unique<hw::RemconColumn>(hw::make_asio_serial_line(path, remcon_serial()), co);
    auto st = col->connect();
    INFO(st.message());
    REQUIRE_FALSE(st);
  }
  ~Rig() {
    col.reset();
    fake.reset();
    if (!link.empty()) std::filesystem::remove(link);
  }
  double plant_value(const char* name) const { return plant->get(name).value(); }
  bool sent(const std::string& request) const {
    for (const auto& r : fake->requests())
      if (r == request) return true;
    return false;
  }
};

double elapsed_ms(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

bool has(const core::Error& e, const std::string& text) {
  return e.message().find(text) != std::string::npos;
}

}  // namespace

TEST_CASE("RemCon32: every column parameter is set through the fake onto the plant and read back",
          "[unit][remcon][pty]") {
  Rig rig;
  CHECK(rig.col->connected());
  CHECK(rig.col->version().find("SmartSEM") != std::string::npos);
  struct Case {
    const char* name;
    double value;
    const char* wire;  ///< the command the SEM must have received
  };
  const Case cases[] = {
      {"magnification", 5.5e4, "MAG 55000"},
      {"magnification", 12.5, "MAG 12.5"},  // a low magnification keeps its fraction
      {"wd_mm", 8.25, "FOCS 8.25"},
      {"probe_current_pa", 250, "PROB 2.5e-10"},  // pA on our side, A on the wire
      {"brightness", 47.5, "BGTT 47.5"},
      {"contrast", 61, "CRST 61"},
      {"blanked", 1, "BBLK 1"},
      {"blanked", 0, "BBLK 0"},
      {"aperture_um", 70, "APER 3"},
      {"aperture_um", 30, "APER 1"},
      {"external_scan", 1, "EDX 1"},
      {"external_scan", 0, "EDX 0"},
  };
  for (const auto& c : cases) {
    INFO(c.name << " = " << c.value);
    auto st = rig.col->set(c.name, c.value);
    INFO(st.message());
    REQUIRE_FALSE(st);
    CHECK(rig.sent(c.wire));
    CHECK(rig.plant_value(c.name) == Approx(c.value));
    auto back = rig.col->get(c.name);
    INFO(back.error().message());
    REQUIRE(back);
    CHECK(*back == Approx(c.value));
  }
  CHECK(rig.col->params().size() == 12);
}

TEST_CASE("RemCon32: stigmators go out together and keep the other axis", "[unit][remcon][pty]") {
  Rig rig;
  REQUIRE_FALSE(rig.col->set("stigmator_x", 12.5));
  CHECK(rig.sent("STIM 12.5 0"));
  REQUIRE_FALSE(rig.col->set("stigmator_y", -40));
  CHECK(rig.sent("STIM 12.5 -40"));
  CHECK(rig.plant_value("stigmator_x") == Approx(12.5));
  CHECK(rig.plant_value("stigmator_y") == Approx(-40));
  CHECK(rig.col->get("stigmator_x").value() == Approx(12.5));
  CHECK(rig.col->get("stigmator_y").value() == Approx(-40));
}

TEST_CASE("RemCon32: scan rotation runs 0..360 on the wire and switches SRON",
          "[unit][remcon][pty]") {
  Rig rig;
  REQUIRE_FALSE(rig.col->set("scan_rotation_deg", -10));
  CHECK(rig.sent("SRO 350"));
  CHECK(rig.sent("SRON 1"));
  CHECK(rig.plant_value("scan_rotation_deg") == Approx(-10));
  CHECK(rig.col->get("scan_rotation_deg").value() == Approx(-10));
  REQUIRE_FALSE(rig.col->set("scan_rotation_deg", 45));
  CHECK(rig.col->get("scan_rotation_deg").value() == Approx(45));
  REQUIRE_FALSE(rig.col->set("scan_rotation_deg", 0));
  CHECK(rig.sent("SRON 0"));
  CHECK(rig.plant_value("scan_rotation_deg") == Approx(0));
}

TEST_CASE("RemCon32: an EHT set waits until the actual EHT reaches it", "[unit][remcon][pty]") {
  Rig rig;  // the fake ramps 20 kV/s from the plant's 10 kV
  const auto t0 = std::chrono::steady_clock::now();
  auto st = rig.col->set("beam_kv", 20);
  INFO(st.message());
  REQUIRE_FALSE(st);
  CHECK(elapsed_ms(t0) > 400);  // 10 kV at 20 kV/s is 500 ms, less one poll's tolerance
  CHECK(rig.col->get("beam_kv").value() == Approx(20).margin(0.05));
  CHECK(rig.plant_value("beam_kv") == Approx(20));
  int polls = 0;
  for (const auto& r : rig.fake->requests()) polls += r == "EHT?";
  CHECK(polls >= 3);  // busy polling, not one read

  auto slow = fast_fake();
  slow.eht_ramp_kv_per_s = 0.5;
  auto co = fast_column();
  co.eht_settle_timeout = 300ms;
  Rig lag(slow, co);
  st = lag.col->set("beam_kv", 25);
  REQUIRE(st);
  CHECK(st.code == make_error_code(core::Errc::timeout));
  CHECK(has(st, "EHT did not reach 25 kV within 300 ms"));
}

TEST_CASE("RemCon32: switching to external scan waits for the slow EDX", "[unit][remcon][pty]") {
  Rig rig;
  const auto t0 = std::chrono::steady_clock::now();
  REQUIRE_FALSE(rig.col->set("external_scan", 1));
  CHECK(elapsed_ms(t0) >= 300);
  CHECK(rig.fake->external_scan());
  CHECK(rig.col->get("external_scan").value() == 1);
}

TEST_CASE("RemCon32: each error code 600-617 becomes a clear error", "[unit][remcon][pty]") {
  Rig rig;
  for (int code = 600; code <= 617; ++code) {
    rig.fake->set_error("MAG", code);
    auto st = rig.col->set("magnification", 2000);
    INFO(code << ": " << st.message());
    REQUIRE(st);
    CHECK(has(st, fmt::format("error {}", code)));
    const auto meaning = hw::remcon::error_meaning(code);
    CHECK(has(st, meaning.empty() ? std::string("not in the RemCon32 error table")
                                  : std::string(meaning)));
    CHECK(has(st, "'MAG 2000'"));
    CHECK(has(st, "magnification = 2000 x"));
    CHECK(has(st, "RemCon32 on "));
    CHECK(st.code == make_error_code(hw::remcon::error_errc(code)));
    CHECK(rig.plant_value("magnification") == Approx(1000));  // unchanged
    // The query is its own command word: unaffected, and it pairs correctly after the error.
    CHECK(rig.col->get("magnification").value() == Approx(1000));
    rig.fake->set_error("MAG", -1);
    // The exchange after an error pairs correctly.
    CHECK(rig.col->get("wd_mm").value() == Approx(10));
  }
  rig.fake->set_error("MAG?", 604);
  auto got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(
      has(got.error(), "'MAG?' (reading magnification) refused with error 604 (command timeout)"));
  // The fake's own refusal of an out-of-range value comes back as 603.
  rig.fake->clear_errors();
  auto st = rig.col->command("FOCS 500", "wd_mm = 500 mm");
  REQUIRE_FALSE(st);
  CHECK(has(st.error(), "refused with error 603 (parameter out of range)"));
}

TEST_CASE("RemCon32: '#' (invalid command) is a clear error", "[unit][remcon][pty]") {
  Rig rig;
  rig.fake->set_error("FOCS", 0);
  auto st = rig.col->set("wd_mm", 7);
  REQUIRE(st);
  CHECK(st.code == make_error_code(core::Errc::invalid_argument));
  CHECK(has(st, "'FOCS 7' (wd_mm = 7 mm) refused as invalid ('#'"));
  CHECK(rig.col->get("magnification").value() == Approx(1000));
  // The fake's own '#' for a wrong argument count.
  auto r = rig.col->command("MAG 1 2");
  REQUIRE_FALSE(r);
  CHECK(has(r.error(), "refused as invalid"));
}

TEST_CASE("RemCon32: a silent SEM fails within the timeout and the line recovers",
          "[unit][remcon][pty]") {
  Rig rig;
  rig.fake->set_silent(true);
  auto t0 = std::chrono::steady_clock::now();
  auto got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(elapsed_ms(t0) < 400 + 1000);  // bounded by the timeout, with room for a loaded machine
  CHECK(got.error().code == make_error_code(core::Errc::timeout));
  CHECK(has(got.error(),
            "no acknowledge ('@' or '#') to 'MAG?' (reading magnification) within "
            "400 ms"));
  // Resynchronising needs a reply too: still silent, still bounded.
  t0 = std::chrono::steady_clock::now();
  REQUIRE(rig.col->set("wd_mm", 9));
  CHECK(elapsed_ms(t0) < 400 + 1500 + 1000);
  rig.fake->set_silent(false);
  REQUIRE_FALSE(rig.col->set("magnification", 4000));
  CHECK(rig.col->get("magnification").value() == Approx(4000));
  CHECK(rig.col->get("wd_mm").value() == Approx(10));
}

TEST_CASE(
    "RemCon32: garbled, dropped and duplicated lines give clear errors and the next "
    "command pairs",
    "[unit][remcon][pty]") {
  Rig rig;
  REQUIRE_FALSE(rig.col->set("magnification", 3000));
  REQUIRE_FALSE(rig.col->set("wd_mm", 6.5));

  rig.fake->set_garbage(true);
  auto got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(got.error().code == make_error_code(core::Errc::protocol_error));
  CHECK(has(got.error(), "garbled reply '#\\x7f?@!garbled' to 'MAG?'"));
  rig.fake->set_garbage(false);
  CHECK(rig.col->get("wd_mm").value() == Approx(6.5));

  rig.fake->fault_next(Fault::garble_result);
  got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(has(got.error(), "garbled result"));
  CHECK(rig.col->get("wd_mm").value() == Approx(6.5));

  rig.fake->fault_next(Fault::drop_result);
  got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(got.error().code == make_error_code(core::Errc::timeout));
  CHECK(has(got.error(),
            "'MAG?' (reading magnification) acknowledged but no result within "
            "1500 ms"));
  CHECK(rig.col->get("wd_mm").value() == Approx(6.5));

  rig.fake->fault_next(Fault::drop_ack);
  got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(has(got.error(), "no acknowledge"));
  CHECK(has(got.error(), "skipped '>3000'"));
  CHECK(rig.col->get("wd_mm").value() == Approx(6.5));

  rig.fake->fault_next(Fault::duplicate_result, 3);
  for (int i = 0; i < 3; ++i) {
    CHECK(rig.col->get("magnification").value() == Approx(3000));
    CHECK(rig.col->get("wd_mm").value() == Approx(6.5));
    CHECK(rig.col->get("contrast").value() == Approx(50));
  }
}

TEST_CASE("RemCon32: a 3 s stall times out and its late reply never pairs with the next command",
          "[unit][remcon][pty][slow]") {
  Rig rig;
  REQUIRE_FALSE(rig.col->set("magnification", 3000));
  rig.fake->stall_next(3000ms);
  const auto t0 = std::chrono::steady_clock::now();
  auto got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(elapsed_ms(t0) < 1500 + 1000);
  CHECK(has(got.error(), "acknowledged but no result within 1500 ms"));
  // The late '>3000' arrives while the next exchange runs: it must not answer FOC?.
  auto wd = rig.col->get("wd_mm");
  INFO(wd.error().message());
  REQUIRE(wd);
  CHECK(*wd == Approx(10));
  CHECK(rig.col->get("magnification").value() == Approx(3000));

  // With the default 10 s result timeout a 3 s reply is simply slow.
  auto co = fast_column();
  co.result_timeout = 10000ms;
  Rig patient(fast_fake(), co);
  patient.fake->stall_next(3000ms);
  CHECK(patient.col->get("magnification").value() == Approx(1000));
}

TEST_CASE("RemCon32: the column survives the line dropping and reconnects when the SEM returns",
          "[unit][remcon][pty][slow]") {
  Rig rig(fast_fake(), fast_column(), /*linked=*/true);
  REQUIRE_FALSE(rig.col->set("magnification", 2500));

  // Gone: the call fails clearly (hang-up, reopening the line fails), nothing blocks.
  rig.fake->stop();
  std::filesystem::remove(rig.link);
  auto t0 = std::chrono::steady_clock::now();
  auto got = rig.col->get("magnification");
  REQUIRE_FALSE(got);
  CHECK(elapsed_ms(t0) < 3000);
  CHECK(got.error().code == make_error_code(core::Errc::unavailable));
  CHECK(has(got.error(), "the line dropped"));
  CHECK(has(got.error(), "reopening it failed"));
  CHECK_FALSE(rig.col->connected());
  got = rig.col->get("magnification");  // still gone: still a clear error
  REQUIRE_FALSE(got);
  CHECK(has(got.error(), "reopening it failed"));

  // Back on a new pseudo-terminal behind the same link: the next call reconnects.
  REQUIRE_FALSE(rig.fake->restart());
  got = rig.col->get("magnification");
  INFO(got.error().message());
  REQUIRE(got);
  CHECK(*got == Approx(2500));
  CHECK(rig.col->connected());

  // A drop and return between two calls is invisible to the caller.
  REQUIRE_FALSE(rig.fake->restart());
  REQUIRE_FALSE(rig.col->set("wd_mm", 12));
  CHECK(rig.plant_value("wd_mm") == Approx(12));
}

TEST_CASE("RemCon32: Point Electronic mode (CR only, no BBL?)", "[unit][remcon][pty]") {
  auto fo = fast_fake();
  fo.point_electronic = true;
  auto co = fast_column();
  auto pe = hw::RemconOptions::point_electronic();
  co.eol = pe.eol;
  co.blank_query = pe.blank_query;
  co.label = pe.label;
  Rig rig(fo, co);
  auto got = rig.col->get("blanked");
  REQUIRE_FALSE(got);
  CHECK(has(got.error(), "no BBL?"));
  REQUIRE_FALSE(rig.col->set("blanked", 1));
  CHECK(rig.plant_value("blanked") == 1);
  CHECK(rig.col->get("blanked").value() == 1);  // the shadow of the last set
  REQUIRE_FALSE(rig.col->set("magnification", 777));
  CHECK(rig.col->get("magnification").value() == Approx(777));
  for (const auto& r : rig.fake->requests()) CHECK(r != "BBL?");
  // The fake has no BBL? in this mode: asked anyway, it answers unknown command.
  auto raw = rig.col->command("BBL?");
  REQUIRE_FALSE(raw);
  CHECK(has(raw.error(), "error 600 (unknown command)"));
}

TEST_CASE("RemCon32: a line that answers but is not SmartSEM is refused at connect",
          "[unit][remcon][pty]") {
  auto fo = fast_fake();
  fo.version = "LEO 1530 remote";
  auto plant = std::make_shared<hw::InMemoryColumnPlant>();
  hw::FakeRemcon32 fake(plant, fo);
  REQUIRE_FALSE(fake.start());
  hw::RemconColumn col(hw::make_asio_serial_line(fake.device_path(), remcon_serial()),
                       fast_column());
  auto st = col.connect();
  REQUIRE(st);
  CHECK(has(st, "'VER?' answered 'LEO 1530 remote', which does not name SmartSEM"));
  CHECK_FALSE(col.connected());

  hw::RemconColumn nowhere(hw::make_asio_serial_line("/nonexistent/ttyS9", remcon_serial()));
  st = nowhere.connect();
  REQUIRE(st);
  CHECK(has(st, "RemCon32 on /nonexistent/ttyS9"));
}

TEST_CASE("RemCon32: the fake at its default 50 ms replies", "[unit][remcon][pty]") {
  hw::FakeRemcon32::Options fo;  // defaults: 50 ms between '@' and the result
  Rig rig(fo, hw::RemconOptions{});
  const auto t0 = std::chrono::steady_clock::now();
  REQUIRE_FALSE(rig.col->set("contrast", 33));
  const double ms = elapsed_ms(t0);
  CHECK(ms >= 50);
  CHECK(ms < 1000);
  CHECK(rig.col->get("contrast").value() == Approx(33));
}
