// The fresh-frame gate: after a move, a frame scanned during the move or the settle time is never
// handed out; after a parameter change, only frames with its settings; repeats of an earlier
// scan end the wait as a frozen stream.
#include <deque>

#include <catch2/catch.hpp>

#include "semservo/tasks/fresh_frame_gate.hpp"
#include "semservo/tasks/task.hpp"

namespace {

using namespace semservo;
using namespace std::chrono_literals;

/// A scripted stream: frames `period_ns` apart on the frames' clock; wait_frame hands out the
/// next one past `after` (a live stream's frames arrive in order), timeout when none is left.
class ScriptedFrames final : public tasks::FrameSource {
 public:
  std::int64_t period_ns = 100'000'000;
  std::deque<core::FramePtr> pending;
  core::FramePtr newest;

  core::FramePtr make(std::uint64_t seq, std::int64_t start_ns, std::uint64_t gen = 0) {
    auto f = std::make_shared<core::Frame>();
    f->header.sequence = seq;
    f->header.scan_start_ns = start_ns;
    f->header.scan_end_ns = start_ns + period_ns;
    f->header.settings_generation = gen;
    return f;
  }
  /// Frames seq..seq+n-1, back to back from start_ns.
  void stream(std::uint64_t seq, std::int64_t start_ns, int n, std::uint64_t gen = 0) {
    for (int i = 0; i < n; ++i) pending.push_back(make(seq + i, start_ns + i * period_ns, gen));
  }
  core::FramePtr latest() override { return newest; }
  core::Result<core::FramePtr> wait_frame(std::uint64_t after, std::uint64_t min_gen,
                                          std::chrono::milliseconds, std::stop_token) override {
    while (!pending.empty()) {
      auto f = pending.front();
      pending.pop_front();
      newest = f;
      if (f->header.sequence > after && f->header.settings_generation >= min_gen) return f;
    }
    return core::Error(core::Errc::timeout, "no frame");
  }
  core::Result<double> get_param(const std::string&) override { return 0.0; }
  /// What the image server says its next frame is (0: it does not say).
  std::uint64_t next_scan = 0;
  std::uint64_t next_scan_sequence() override { return next_scan; }
  core::Result<tasks::ParamChange> set_param(const std::string&, double v) override {
    return tasks::ParamChange{v, 0, 0};
  }
};

core::Status no_cancel() { return {}; }

}  // namespace

TEST_CASE("after a move the gate skips the frame in progress and frames scanned while settling",
          "[unit][tasks]") {
  ScriptedFrames src;
  src.newest = src.make(10, 1'000'000'000);  // the newest frame at the move: ends at 1.1 s
  // A 250 ms settle: #11 is in progress at the move, #12 starts at 1.2 s and #13 at 1.3 s, both
  // before 1.1 s + 250 ms; #14 (1.4 s) is the first scanned after the settle time.
  tasks::FreshFrameGate gate(&src, {std::chrono::milliseconds(250), 5});
  gate.mark_moved();
  src.stream(11, 1'100'000'000, 5);
  auto f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 14);
  CHECK_FALSE(gate.frozen());
  // No move since: the next frame is fresh at once.
  f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 15);
}

TEST_CASE(
    "with a settle time shorter than a frame the first frame after the one in progress is "
    "fresh",
    "[unit][tasks]") {
  ScriptedFrames src;
  src.newest = src.make(10, 0);
  tasks::FreshFrameGate gate(&src, {std::chrono::milliseconds(20), 5});
  gate.mark_moved();
  src.stream(11, src.period_ns, 3);
  auto f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 12);
}

TEST_CASE("after a move the gate skips every frame the image server started before it",
          "[unit][tasks]") {
  ScriptedFrames src;
  src.newest = src.make(10, 1'000'000'000);
  // The image server scans ahead of a loaded control server: at the move it has already
  // started #15, so #11-#15 are on their way and #16 is the first scanned after the move.
  src.next_scan = 16;
  tasks::FreshFrameGate gate(&src, {std::chrono::milliseconds(0), 5});
  gate.mark_moved();
  src.stream(11, 1'100'000'000, 8);
  auto f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 16);
  // Without the server's word only the frame in progress at the newest frame received is
  // skipped: #12 would be taken, though scanned before the move.
  ScriptedFrames blind;
  blind.newest = blind.make(10, 1'000'000'000);
  tasks::FreshFrameGate g2(&blind, {std::chrono::milliseconds(0), 5});
  g2.mark_moved();
  blind.stream(11, 1'100'000'000, 8);
  f = g2.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 12);
}

TEST_CASE("repeats of an earlier scan end the wait as a frozen stream", "[unit][tasks]") {
  ScriptedFrames src;
  tasks::FreshFrameGate gate(&src, {std::chrono::milliseconds(0), 3});
  src.stream(1, 0, 1);
  auto f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  // The stream freezes: new sequence numbers, the same scan.
  for (std::uint64_t s = 2; s < 6; ++s) src.pending.push_back(src.make(s, 0));
  f = gate.next(100ms, no_cancel);
  REQUIRE_FALSE(f);
  CHECK(gate.frozen());
  CHECK(f.error().code == make_error_code(core::Errc::unavailable));
  CHECK_THAT(f.error().message(), Catch::StartsWith("frozen image stream: 3 frames in a row"));
}

TEST_CASE("after a parameter change only frames from its first effective frame on are fresh",
          "[unit][tasks]") {
  ScriptedFrames src;
  tasks::FreshFrameGate gate(&src);
  gate.mark_param({1.0, 7, 2});
  src.stream(1, 0, 6, 1);
  src.stream(7, 6 * src.period_ns, 2, 2);
  auto f = gate.next(100ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 7);
  f = gate.next(10ms, no_cancel);
  REQUIRE(f);
  CHECK((*f)->header.sequence == 8);
  f = gate.next(10ms, no_cancel);
  REQUIRE_FALSE(f);
  CHECK(f.error().code == make_error_code(core::Errc::timeout));
  CHECK_THAT(f.error().message(), Catch::Contains("after frame 8"));
}

TEST_CASE("a cancel ends the wait with its status", "[unit][tasks]") {
  ScriptedFrames src;
  tasks::FreshFrameGate gate(&src);
  auto f = gate.next(1000ms, [] { return core::Error(core::Errc::cancelled, "stop"); });
  REQUIRE_FALSE(f);
  CHECK(f.error().message() == "stop");
}
