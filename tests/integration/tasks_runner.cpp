// Tasks through client_lib against both daemons with authentication on: start / progress /
// cancel / result, the hardware lease, run directories, and roles.
#include <cstdio>
#include <fstream>

#include <catch2/catch.hpp>
#include <nlohmann/json.hpp>

#include "semservo/io/image_file.hpp"
#include "semservo/tasks/run_dir.hpp"
#include "semservo_test/loopback_rig.hpp"
#include "tasks_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace pb = semservo::v1;
using test::TasksRig;
namespace fs = std::filesystem;

namespace {
nlohmann::json read_json(const fs::path& p) {
  std::ifstream f(p);
  return nlohmann::json::parse(f);
}
pb::DeviceCommand stage(const char* action, std::vector<double> values = {}) {
  pb::DeviceCommand c;
  c.set_device("stage");
  c.set_action(action);
  for (double v : values) c.add_values(v);
  return c;
}
}  // namespace

TEST_CASE("quality-monitor: start, progress for every frame, result and run directory",
          "[integration][tasks]") {
  TasksRig rig;
  auto c = rig.client("ops");
  client::TaskClient tasks(*c);
  std::vector<pb::TaskProgress> progress;
  auto r = tasks.run("quality-monitor", {{"frames", std::int64_t{6}}}, 20s,
                     [&](const pb::TaskProgress& p) { progress.push_back(p); });
  REQUIRE(r.ok());
  CHECK(r->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(r->status().code() == pb::OK);
  CHECK(r->frames_used() == 6);
  CHECK(r->metrics().at("frames") == 6);
  CHECK(r->metrics().at("min_snr_db") == 3.0);  // the [tasks.quality-monitor] config default
  CHECK(std::isfinite(r->metrics().at("snr_db_mean")));
  // The run's start and one event per frame, with increasing frame sequences.
  REQUIRE(progress.size() >= 7);
  std::uint64_t last = 0;
  int with_frames = 0;
  for (const auto& p : progress) {
    if (p.frame_sequence() == 0) continue;
    CHECK(p.frame_sequence() > last);
    last = p.frame_sequence();
    CHECK(p.metrics().count("snr_db") == 1);
    ++with_frames;
  }
  CHECK(with_frames == 6);

  const fs::path run = r->run_dir();
  CHECK(run.parent_path() == rig.dir / "runs");
  CHECK(read_json(run / "params.json")["params"]["frames"] == 6);
  auto summary = read_json(run / "summary.json");
  CHECK(summary["state"] == "succeeded");
  CHECK(summary["frames_used"] == 6);
  for (const char* f : {"iterations.csv", "frames/first.tiff", "frames/best.tiff",
                        "frames/worst.tiff", "plots/snr.png"}) {
    INFO(f);
    CHECK(fs::exists(run / f));
  }
  auto tiff = io::read_tiff_info((run / "frames/best.tiff").string());
  REQUIRE(tiff.ok());
  REQUIRE(tiff->metadata.is_object());
  CHECK(tiff->metadata["frame"]["width"] == 128);
  CHECK(tiff->pixel_size_nm > 0);
  auto listed = tasks::list_runs(rig.dir / "runs");
  REQUIRE(listed.size() == 1);
  CHECK(listed[0].run_id == r->run_id());
}

TEST_CASE("cancel ends a run with CANCELLED and a second watcher sees the same run",
          "[integration][tasks]") {
  TasksRig rig;
  auto a = rig.client("ops");
  auto b = rig.client("watcher");
  client::TaskClient ta(*a), tb(*b);
  auto s = ta.start("quality-monitor", {{"frames", std::int64_t{0}}});  // until cancelled
  REQUIRE(s.ok());
  auto st = tb.status(s->run_id());  // the viewer follows the run
  REQUIRE(st.ok());
  REQUIRE(st->runs_size() == 1);
  CHECK(st->runs(0).state() == pb::TASK_STATE_RUNNING);
  std::this_thread::sleep_for(300ms);
  CHECK(tb.cancel(s->run_id()).code == core::Errc::permission_denied);  // viewers cannot cancel
  REQUIRE_FALSE(ta.cancel(s->run_id()));
  auto ra = ta.wait(s->run_id(), 10s);
  auto rb = tb.wait(s->run_id(), 10s);
  REQUIRE(ra.ok());
  REQUIRE(rb.ok());
  CHECK(ra->state() == pb::TASK_STATE_CANCELLED);
  CHECK(ra->metrics().count("snr_db_mean") == 1);  // what it measured until then is kept
  CHECK(rb->run_id() == ra->run_id());
  CHECK(ra->frames_used() > 0);
  CHECK(ra->frames_used() == rb->frames_used());
}

TEST_CASE("one hardware task at a time, cancel leaves the stage where it is",
          "[integration][tasks]") {
  TasksRig rig;
  auto c = rig.client("ops");
  client::TaskClient tasks(*c);
  REQUIRE(tasks.device(stage("read")).ok());
  // 100 V at 50 V/s: about two seconds of motion.
  auto move = tasks.start("stage-move", {{"x", 100.0}, {"rate_v_per_s", 50.0}});
  REQUIRE(move.ok());
  std::this_thread::sleep_for(300ms);
  auto second = tasks.start("stage-move", {{"y", 10.0}});
  REQUIRE_FALSE(second.ok());
  CHECK(second.error().code == core::Errc::busy);
  CHECK_THAT(second.error().reason, Catch::Contains(move->run_id()));
  auto manual = tasks.device(stage("move", {5.0}));
  CHECK(manual.error().code == core::Errc::busy);
  CHECK(tasks.device(stage("read")).ok());  // reads need no lease
  auto observer =
      tasks.run("quality-monitor", {{"frames", std::int64_t{2}}}, 10s);  // observers run alongside
  REQUIRE(observer.ok());
  CHECK(observer->state() == pb::TASK_STATE_SUCCEEDED);

  const auto t0 = std::chrono::steady_clock::now();
  REQUIRE_FALSE(tasks.cancel());  // empty: the run holding the lease
  auto r = tasks.wait(move->run_id(), 5s);
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  REQUIRE(r.ok());
  CHECK(r->state() == pb::TASK_STATE_CANCELLED);
  CHECK(r->status().code() == pb::CANCELLED);
  CHECK(ms < 500);
  auto after = tasks.device(stage("read"));
  REQUIRE(after.ok());
  const double stopped = after->device().position(0);
  CHECK(stopped > 5);
  CHECK(stopped < 100);
  CHECK(r->metrics().at("x_V") == Approx(stopped).margin(1e-3));
  std::this_thread::sleep_for(200ms);
  CHECK(tasks.device(stage("read"))->device().position(0) == Approx(stopped).margin(1e-3));
  CHECK(rig.plant->voltage_v(0) == Approx(stopped).margin(1e-3));  // the amplifier's truth
  CHECK(read_json(fs::path(r->run_dir()) / "summary.json")["state"] == "cancelled");
  // The lease is free again.
  auto done = tasks.run("stage-move", {{"x", 20.0}}, 10s);
  REQUIRE(done.ok());
  CHECK(done->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(rig.plant->voltage_v(0) == Approx(20.0).margin(1e-3));
}

TEST_CASE("a viewer sees frames and status but cannot move the stage or start tasks",
          "[integration][tasks][auth]") {
  TasksRig rig;
  auto v = rig.client("watcher");
  CHECK(v->status().ok());
  CHECK(v->grab().ok());
  client::TaskClient tasks(*v);
  CHECK(tasks.device(stage("read")).ok());
  auto move = tasks.device(stage("move", {10.0}));
  REQUIRE_FALSE(move.ok());
  CHECK(move.error().code == core::Errc::permission_denied);
  CHECK_THAT(move.error().reason,
             Catch::Contains("role viewer") && Catch::Contains("needs operator"));
  auto task = tasks.start("stage-move", {{"x", 10.0}});
  CHECK(task.error().code == core::Errc::permission_denied);
  CHECK(v->set_param("magnification", 2000).error().code == core::Errc::permission_denied);
  CHECK(rig.plant->voltage_v(0) == 0.0);
  // The operator may.
  auto o = rig.client("ops");
  CHECK(o->set_param("magnification", 2000).ok());
}

TEST_CASE("a wrong key or no key is refused, and repeated failures lock the key out",
          "[integration][tasks][auth]") {
  TasksRig rig;
  client::ClientOptions wrong;
  auth::Credentials forged{"ops", auth::random_bytes(32)};
  wrong.authenticate = auth::make_client_authenticate(forged);
  client::Client c1(wrong);
  auto st = c1.connect("127.0.0.1", rig.control_port);
  REQUIRE(st);
  CHECK(st.code == core::Errc::unauthenticated);
  CHECK_THAT(st.reason, Catch::Contains("authentication failed for key id 'ops'"));

  client::Client none;
  auto st2 = none.connect("127.0.0.1", rig.control_port);
  REQUIRE(st2);
  CHECK(st2.code == core::Errc::unauthenticated);

  // max_failures = 3: after three wrong proofs even the right key is told to wait.
  for (int i = 0; i < 2; ++i) {
    client::Client c(wrong);
    CHECK(c.connect("127.0.0.1", rig.control_port).code == core::Errc::unauthenticated);
  }
  client::Client right(rig.options("ops"));
  auto locked = right.connect("127.0.0.1", rig.control_port);
  REQUIRE(locked);
  CHECK(locked.code == core::Errc::unauthenticated);
  CHECK_THAT(locked.reason, Catch::Contains("too many failed authentication attempts") &&
                                Catch::Contains("retry in 30 s"));
  // Other keys are not affected.
  client::Client other(rig.options("watcher"));
  CHECK_FALSE(other.connect("127.0.0.1", rig.control_port));
}

TEST_CASE(
    "forged proofs from one address lock out that address only, never the key's holder elsewhere",
    "[integration][tasks][auth]") {
  TasksRig rig;  // max_failures = 3, lockout_s = 30
  const auth::Credentials forged{"ops", auth::random_bytes(32)};
  // An attacker on another address (127.0.0.2) sends six forged proofs for the operator's key.
  auto attempt = [&](const auth::Credentials& creds) {
    test::RawSocket s(rig.control_port, "127.0.0.2");
    auto h = s.hello();
    REQUIRE(h);
    REQUIRE(h->body_case() == net::Envelope::kHello);
    auto req = auth::make_client_authenticate(creds)(h->hello().auth_challenge());
    REQUIRE(req);
    net::Envelope e;
    e.set_request_id(2);
    *e.mutable_auth_request() = *req;
    s.send(e);
    auto r = s.receive();
    REQUIRE(r);
    REQUIRE(r->body_case() == net::Envelope::kAuthReply);
    return r->auth_reply().status().reason();
  };
  for (int i = 0; i < 6; ++i) CHECK_THAT(attempt(forged), Catch::Contains("key id 'ops'"));
  CHECK_THAT(
      attempt(forged),
      Catch::Contains("too many failed authentication attempts for key id 'ops' from 127.0.0.2"));
  // The operator, on 127.0.0.1, logs in at once.
  client::Client right(rig.options("ops"));
  auto st = right.connect("127.0.0.1", rig.control_port);
  INFO(st.message());
  CHECK_FALSE(st);
  // The attacker's address stays locked out even with the right key.
  auto real = auth::load_credentials((rig.dir / "ops.key").string());
  REQUIRE(real);
  CHECK_THAT(attempt(*real), Catch::Contains("retry in"));
}

#ifdef SEMSERVO_CONTROL_SERVER_BIN
TEST_CASE("a daemon refuses at start-up a key file others can read", "[integration][tasks][auth]") {
  TasksRig rig;
  ::chmod((rig.dir / "credentials.toml").c_str(), 0644);
  const std::string cmd = std::string(SEMSERVO_CONTROL_SERVER_BIN) + " --config " +
                          rig.config.string() + " --listen 127.0.0.1:0 2>&1";
  const auto run = test::run_command(cmd);
  CHECK(run.exit_code == 2);
  CHECK_THAT(run.output, Catch::Contains("credentials.toml is accessible by group or others") &&
                             Catch::Contains("chmod 600"));
}
#endif
