// Fault injection: the image server dies while a frame-driven task runs. The task must end
// Failed with a reason promptly (not hang waiting for frames), nothing resumes by itself when
// the image server comes back, and a new command after the reconnect runs normally.
#include <chrono>

#include <catch2/catch.hpp>

#include "faults_rig.hpp"

using namespace semservo;
using namespace semservo::faults;

TEST_CASE(
    "faults: image server killed during a frame-driven task: the task fails with a reason and "
    "resumes only on a new command",
    "[integration][faults]") {
  FaultRig rig(RigConfig{});
  rig.start_image_server();
  rig.start_control_server();
  REQUIRE(rig.service_error().empty());
  auto& c = rig.client();
  // The control server's link to the image server may still be connecting.
  REQUIRE(eventually([&] { return c.grab(true, 1s).ok(); }, 10000ms));

  // Runs until cancelled, waiting up to 5 s for each frame.
  auto started = FaultRig::start_task(c, "quality-monitor",
                                      {{"frames", integer(0)},
                                       {"timeout_ms", integer(5000)},
                                       {"min_snr_db", number(-20)},
                                       {"save_frames", flag(false)}});
  REQUIRE(started.has_task_started());
  const std::string run_id = started.task_started().run_id();
  REQUIRE(eventually([&] { return rig.events().progress(run_id) >= 3; }));

  const auto killed = std::chrono::steady_clock::now();
  rig.stop_image_server();
  auto res = rig.events().wait(run_id, 10s);
  REQUIRE(res);
  const auto took = std::chrono::duration_cast<std::chrono::milliseconds>(
      std::chrono::steady_clock::now() - killed);
  CAPTURE(res->status().reason(), took.count());
  CHECK(res->state() == pb::TASK_STATE_FAILED);
  CHECK_FALSE(res->status().reason().empty());
  // Ends on the lost link, not on the 5 s frame timeout.
  CHECK(took < 2000ms);
  CHECK(rig.control_alive());

  // The image server returns on the same port: frames resume, the failed run stays failed and
  // nothing new starts by itself.
  rig.start_image_server();
  REQUIRE(eventually([&] { return c.grab(true, 1s).ok(); }, 10s));
  net::Envelope q;
  q.mutable_task_status_request();
  auto st = c.request(q, 5s);
  REQUIRE(st.ok());
  REQUIRE(st->has_task_status_reply());
  for (const auto& run : st->task_status_reply().runs()) {
    CAPTURE(run.run_id());
    CHECK(run.state() != pb::TASK_STATE_RUNNING);
  }
  auto again = FaultRig::start_task(
      c, "quality-monitor",
      {{"frames", integer(3)}, {"min_snr_db", number(-20)}, {"save_frames", flag(false)}});
  REQUIRE(again.has_task_started());
  auto res2 = rig.events().wait(again.task_started().run_id(), 10s);
  REQUIRE(res2);
  CHECK(res2->state() == pb::TASK_STATE_SUCCEEDED);
}
