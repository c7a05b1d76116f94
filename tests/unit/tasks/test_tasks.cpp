#include <cmath>
#include <filesystem>
#include <fstream>

#include <catch2/catch.hpp>
#include <opencv2/imgcodecs.hpp>

#include "semservo/io/image_file.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"
#include "semservo_test/temp_dir.hpp"
#include "task_fakes.hpp"

using namespace semservo;
using namespace semservo::tasks;
namespace pb = semservo::v1;
namespace fs = std::filesystem;

namespace {

struct TempDir : test::TempDir {
  TempDir() : test::TempDir("tasks") {}
};

pb::TaskRequest request(const std::string& task, std::map<std::string, ParamValue> params = {}) {
  pb::TaskRequest r;
  r.set_task(task);
  for (auto& [k, v] : params) to_proto(v, (*r.mutable_params())[k]);
  return r;
}

nlohmann::json read_json(const fs::path& p) {
  std::ifstream f(p);
  return nlohmann::json::parse(f);
}

struct Rig {
  TempDir dir;
  TaskRegistry registry;
  test::StubFrameSource frames;
  test::StubPiezoStage stage;
  DeviceHub hub{&stage, nullptr, nullptr};
  std::unique_ptr<TaskRunner> runner;
  Rig() {
    REQUIRE_FALSE(register_device_tasks(registry));
    REQUIRE_FALSE(register_quality_tasks(registry));
    RunnerOptions o;
    o.runs_dir = dir.path / "runs";
    runner = std::make_unique<TaskRunner>(registry, &frames, &hub, o);
    stage.connect();
    stage.enable();
  }
};

}  // namespace

TEST_CASE("parameters are typed, ranged and defaulted", "[unit][tasks]") {
  std::vector<ParamSpec> specs = {integer_param("steps", 10, 1, 100, "", "steps"),
                                  number_param("gain", 0.5, 0, 1, "", "gain"),
                                  text_param("method", "brenner", {"brenner", "tenengrad"}, "m"),
                                  flag_param("save", true, "s")};
  auto ok =
      resolve_params("af", specs, {{"steps", std::int64_t{20}}, {"gain", std::string("0.25")}},
                     {{"method", std::string("tenengrad")}});
  REQUIRE(ok.ok());
  CHECK(ok->integer("steps") == 20);
  CHECK(ok->number("gain") == 0.25);
  CHECK(ok->text("method") == "tenengrad");  // from the config default
  CHECK(ok->flag("save"));
  CHECK(ok->number("steps") == 20.0);

  auto unknown = resolve_params("af", specs, {{"stpes", std::int64_t{3}}});
  CHECK_THAT(unknown.error().reason,
             Catch::Contains("no parameter 'stpes'") && Catch::Contains("steps, gain"));
  auto range = resolve_params("af", specs, {{"steps", std::int64_t{0}}});
  CHECK(range.error().code == core::Errc::out_of_range);
  CHECK_THAT(range.error().reason, Catch::Contains("steps = 0") && Catch::Contains("[1, 100]"));
  auto type = resolve_params("af", specs, {{"steps", 2.5}});
  CHECK_THAT(type.error().reason, Catch::Contains("not a integer"));
  auto choice = resolve_params("af", specs, {{"method", std::string("vollath")}});
  CHECK_THAT(choice.error().reason, Catch::Contains("not one of: brenner, tenengrad"));
  CHECK(std::holds_alternative<std::int64_t>(guess_value("12")));
  CHECK(std::holds_alternative<double>(guess_value("1.5")));
  CHECK(std::holds_alternative<bool>(guess_value("true")));
  CHECK(std::holds_alternative<std::string>(guess_value("brenner")));
}

TEST_CASE("frames are saved as TIFF with pixels, scale and header", "[unit][tasks]") {
  TempDir d;
  auto rd = RunDir::create(d.path, "r1");
  REQUIRE(rd.ok());
  CHECK_FALSE(RunDir::create(d.path, "r1").ok());  // never reuses a folder
  core::Frame f;
  f.header.sequence = 42;
  f.header.pixel_size_nm = 2.5;
  f.header.bit_depth = 16;
  f.image = cv::Mat(16, 24, CV_16U);
  cv::randu(f.image, 0, 65535);
  auto rel = rd->save_frame("best", f, {{"snr_db", 12.5}});
  REQUIRE(rel.ok());
  const auto path = (rd->path() / *rel).string();
  cv::Mat back = cv::imread(path, cv::IMREAD_UNCHANGED);
  REQUIRE(back.type() == CV_16U);
  CHECK(cv::norm(back, f.image, cv::NORM_INF) == 0);
  // The io module's frame TIFF: the pixel size in the resolution tags, the header and the extra
  // fields in the description.
  auto info = io::read_tiff_info(path);
  REQUIRE(info.ok());
  CHECK(info->pixel_size_nm == Approx(2.5).epsilon(1e-6));
  REQUIRE(info->metadata.is_object());
  CHECK(info->metadata["frame"]["sequence"] == 42);
  CHECK(info->metadata["frame"]["pixel_size_nm"] == 2.5);
  CHECK(info->metadata["extra"]["snr_db"] == 12.5);
  auto back_frame = io::read_frame_tiff(path);
  REQUIRE(back_frame.ok());
  CHECK((*back_frame)->header.sequence == 42);
  CHECK((*back_frame)->header.pixel_size_nm == 2.5);

  // A write that fails (here: the frames folder is gone) is an error naming the file, and
  // leaves nothing behind.
  fs::remove_all(rd->path() / "frames");
  auto bad = rd->save_frame("lost", f);
  REQUIRE_FALSE(bad.ok());
  CHECK_THAT(bad.error().message(),
             Catch::Contains("frames/lost.tiff") && Catch::Contains("No such file"));
}

TEST_CASE("quality-monitor measures every frame and writes its run directory", "[unit][tasks]") {
  Rig rig;
  std::mutex m;
  std::vector<pb::Envelope> events;
  rig.runner->watch([&](const pb::Envelope& e) {
    std::lock_guard l(m);
    events.push_back(e);
  });
  auto started = rig.runner->start(
      request("quality-monitor", {{"frames", std::int64_t{8}}, {"min_snr_db", 10.0}}));
  REQUIRE(started.ok());
  auto res = rig.runner->wait(started->run_id(), std::chrono::seconds(20));
  REQUIRE(res);
  CHECK(res->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(res->frames_used() == 8);
  // Truth: 20 log10(40 / 4) = 20 dB.
  CHECK(res->metrics().at("snr_db_mean") == Approx(20.0).margin(2.0));
  CHECK(res->metrics().at("pass_fraction") == 1.0);

  fs::path dir = res->run_dir();
  CHECK(read_json(dir / "params.json")["params"]["frames"] == 8);
  auto summary = read_json(dir / "summary.json");
  CHECK(summary["state"] == "succeeded");
  CHECK(summary["frames_used"] == 8);
  CHECK(fs::exists(dir / "frames" / "best.tiff"));
  CHECK(fs::exists(dir / "plots" / "snr.png"));
  std::ifstream csv(dir / "iterations.csv");
  std::string header, line;
  std::getline(csv, header);
  CHECK_THAT(header, Catch::StartsWith("iteration,frame,t_s,") && Catch::Contains("snr_db"));
  int rows = 0;
  while (std::getline(csv, line)) ++rows;
  CHECK(rows == 8);

  std::lock_guard l(m);
  int progress = 0, results = 0;
  for (const auto& e : events) {
    progress += e.has_task_progress();
    results += e.has_task_result();
  }
  CHECK(progress >= 9);  // the start and one per frame
  CHECK(results == 1);
  CHECK(events.back().has_task_result());
}

TEST_CASE("a quality gate that is not met fails the run with a reason", "[unit][tasks]") {
  Rig rig;
  rig.frames.noise_std = 30;  // about 2.5 dB
  auto s = rig.runner->start(
      request("quality-monitor",
              {{"frames", std::int64_t{4}}, {"min_snr_db", 10.0}, {"require_pass_fraction", 0.5}}));
  REQUIRE(s.ok());
  auto r = rig.runner->wait(s->run_id(), std::chrono::seconds(20));
  REQUIRE(r);
  CHECK(r->state() == pb::TASK_STATE_FAILED);
  CHECK(r->status().code() == pb::FAILED_PRECONDITION);
  CHECK_THAT(r->status().reason(), Catch::Contains("quality gate: 0 of 4 frames"));
}

TEST_CASE("quality-monitor takes a scan-line jitter limit and reports the noise structure",
          "[unit][tasks][jitter]") {
  Rig rig;
  // Impossible limits are refused before anything runs, naming the parameter and the range.
  for (double bad : {-0.1, 1e9, double(INFINITY)}) {
    auto r = rig.runner->start(request("quality-monitor", {{"max_jitter_px", bad}}));
    REQUIRE_FALSE(r.ok());
    CHECK(r.error().code == core::Errc::out_of_range);
    CHECK_THAT(r.error().reason, Catch::Contains("max_jitter_px") && Catch::Contains("[0, 100]"));
  }
  auto text = rig.runner->start(request("quality-monitor", {{"max_jitter_px", std::string("x")}}));
  REQUIRE_FALSE(text.ok());
  CHECK_THAT(text.error().reason, Catch::Contains("max_jitter_px"));
  CHECK(rig.runner->status().runs_size() == 0);

  // StubFrameSource's test frames have no line jitter (white noise on a smooth scene): a 0.3 px
  // limit passes them, and the run reports the limit and the structure it measured.
  auto s = rig.runner->start(
      request("quality-monitor",
              {{"frames", std::int64_t{4}}, {"min_snr_db", 10.0}, {"max_jitter_px", 0.3}}));
  REQUIRE(s.ok());
  auto res = rig.runner->wait(s->run_id(), std::chrono::seconds(20));
  REQUIRE(res);
  CHECK(res->state() == pb::TASK_STATE_SUCCEEDED);
  const auto& m = res->metrics();
  CHECK(m.at("max_jitter_px") == 0.3);
  CHECK(m.at("pass_fraction") == 1.0);
  CHECK(m.at("jitter_px_max") <= 0.3);
  for (const char* k : {"white_noise_std_mean", "line_noise_fraction_mean", "scan_correlation_mean",
                        "jitter_px_mean"}) {
    CHECK(m.count(k) == 1);
  }
  const fs::path dir = res->run_dir();
  CHECK(read_json(dir / "params.json")["params"]["max_jitter_px"] == 0.3);
  CHECK(fs::exists(dir / "plots" / "jitter.png"));
  CHECK(fs::exists(dir / "plots" / "noise_structure.png"));
  std::ifstream csv(dir / "iterations.csv");
  std::string header;
  std::getline(csv, header);
  CHECK_THAT(header, Catch::Contains("white_noise_std") && Catch::Contains("line_noise_fraction") &&
                         Catch::Contains("scan_correlation") && Catch::Contains("jitter_px"));

  // Unset (the default) is no limit, and no max_jitter_px metric.
  auto u = rig.runner->start(request("quality-monitor", {{"frames", std::int64_t{2}}}));
  REQUIRE(u.ok());
  auto ures = rig.runner->wait(u->run_id(), std::chrono::seconds(20));
  REQUIRE(ures);
  CHECK(ures->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(ures->metrics().count("max_jitter_px") == 0);
}

TEST_CASE("bad requests are refused before anything runs", "[unit][tasks]") {
  Rig rig;
  auto unknown = rig.runner->start(request("autofokus"));
  CHECK(unknown.error().code == core::Errc::not_found);
  CHECK_THAT(unknown.error().reason, Catch::Contains("quality-monitor"));
  auto bad = rig.runner->start(request("quality-monitor", {{"frames", std::int64_t{-1}}}));
  CHECK(bad.error().code == core::Errc::out_of_range);
  CHECK(rig.runner->status().runs_size() == 0);
  CHECK_FALSE((fs::exists(rig.dir.path / "runs") && !fs::is_empty(rig.dir.path / "runs")));
}

TEST_CASE("one hardware task at a time, observers run alongside", "[unit][tasks]") {
  Rig rig;
  rig.stage.command_time = std::chrono::milliseconds(20);
  auto move = rig.runner->start(request("stage-move", {{"x", 100.0}}));  // 50 steps of 2 V
  REQUIRE(move.ok());
  CHECK(rig.runner->lease_holder() == move->run_id());
  auto second = rig.runner->start(request("stage-move", {{"y", 10.0}}));
  REQUIRE_FALSE(second.ok());
  CHECK(second.error().code == core::Errc::busy);
  CHECK_THAT(second.error().reason,
             Catch::Contains(move->run_id()) && Catch::Contains("stage-move"));
  pb::DeviceCommand manual;
  manual.set_device("stage");
  manual.set_action("move");
  manual.add_values(5);
  CHECK(rig.runner->device_command(manual).error().code == core::Errc::busy);
  pb::DeviceCommand read;
  read.set_device("stage");
  read.set_action("read");
  CHECK(rig.runner->device_command(read).ok());  // reading is always allowed
  auto observer = rig.runner->start(request("quality-monitor", {{"frames", std::int64_t{3}}}));
  REQUIRE(observer.ok());
  auto obs = rig.runner->wait(observer->run_id(), std::chrono::seconds(10));
  REQUIRE(obs);
  CHECK(obs->state() == pb::TASK_STATE_SUCCEEDED);
  auto done = rig.runner->wait(move->run_id(), std::chrono::seconds(10));
  REQUIRE(done);
  CHECK(done->state() == pb::TASK_STATE_SUCCEEDED);
  CHECK(rig.stage.voltage(0) == 100.0);
  CHECK(done->metrics().at("x_V") == 100.0);
  CHECK_FALSE(rig.runner->lease_holder());
  CHECK(rig.runner->device_command(manual).ok());  // lease free again
  CHECK(rig.stage.voltage(0) == 5.0);
}

TEST_CASE("cancel stops the stage promptly where it is", "[unit][tasks]") {
  Rig rig;
  rig.stage.command_time = std::chrono::milliseconds(20);
  auto move = rig.runner->start(request("stage-move", {{"x", 120.0}}));
  REQUIRE(move.ok());
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  const auto t0 = std::chrono::steady_clock::now();
  REQUIRE_FALSE(rig.runner->cancel(""));  // empty: the hardware task
  auto r = rig.runner->wait(move->run_id(), std::chrono::seconds(5));
  const double latency_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  REQUIRE(r);
  CHECK(r->state() == pb::TASK_STATE_CANCELLED);
  CHECK(r->status().code() == pb::CANCELLED);
  CHECK(latency_ms < 100);  // at most one 20 ms command after the cancel
  const double stopped = rig.stage.voltage(0);
  CHECK(stopped > 0);
  CHECK(stopped < 120);
  const int commands = rig.stage.commands.load();
  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  CHECK(rig.stage.commands.load() == commands);  // nothing moves after the result
  CHECK(rig.stage.voltage(0) == stopped);
  CHECK(r->metrics().at("x_V") == stopped);
  CHECK(read_json(fs::path(r->run_dir()) / "summary.json")["state"] == "cancelled");
  CHECK(rig.runner->cancel(move->run_id()).code == core::Errc::failed_precondition);
}

TEST_CASE("device commands name what is wrong", "[unit][tasks]") {
  Rig rig;
  pb::DeviceCommand c;
  c.set_device("stage");
  c.set_action("move");
  c.add_values(500);
  CHECK_THAT(rig.runner->device_command(c).error().reason, Catch::Contains("outside [-20, 130] V"));
  c.set_device("gripper");
  CHECK(rig.runner->device_command(c).error().code == core::Errc::unavailable);
  c.set_device("laser");
  CHECK_THAT(rig.runner->device_command(c).error().reason,
             Catch::Contains("unknown device 'laser'"));
  rig.stage.disable();
  c.set_device("stage");
  c.set_values(0, 10);
  CHECK_THAT(rig.runner->device_command(c).error().reason, Catch::Contains("enable it first"));
}

TEST_CASE("run directories can be listed and found", "[unit][tasks]") {
  Rig rig;
  auto a = rig.runner->start(request("stage-read"));
  REQUIRE(a.ok());
  REQUIRE(rig.runner->wait(a->run_id(), std::chrono::seconds(5)));
  auto b = rig.runner->start(request("quality-monitor", {{"frames", std::int64_t{1}}}));
  REQUIRE(b.ok());
  REQUIRE(rig.runner->wait(b->run_id(), std::chrono::seconds(5)));
  auto runs = list_runs(rig.dir.path / "runs");
  REQUIRE(runs.size() == 2);
  CHECK(runs[0].run_id == b->run_id());  // newest first
  CHECK(runs[1].summary["task"] == "stage-read");
  auto found = find_run(rig.dir.path / "runs", "stage-read");
  REQUIRE(found.ok());
  CHECK(found->run_id == a->run_id());
  CHECK(find_run(rig.dir.path / "runs", "nope").error().code == core::Errc::not_found);
  CHECK(find_run(rig.dir.path / "runs", "../etc").error().code == core::Errc::invalid_argument);
}

TEST_CASE("a task that throws fails with the reason, and the lease is released", "[unit][tasks]") {
  TempDir d;
  TaskRegistry reg;
  struct Boom final : Task {
    core::Status run(TaskContext&) override { throw std::runtime_error("kaboom"); }
  };
  REQUIRE_FALSE(
      reg.add({"boom", "throws", true, false, {}, [] { return std::make_unique<Boom>(); }}));
  CHECK(reg.add({"boom", "again", false, false, {}, [] { return std::make_unique<Boom>(); }}));
  RunnerOptions o;
  o.runs_dir = d.path;
  TaskRunner runner(reg, nullptr, nullptr, o);
  auto s = runner.start(request("boom"));
  REQUIRE(s.ok());
  auto r = runner.wait(s->run_id(), std::chrono::seconds(5));
  REQUIRE(r);
  CHECK(r->state() == pb::TASK_STATE_FAILED);
  CHECK_THAT(r->status().reason(), Catch::Contains("kaboom"));
  CHECK_FALSE(runner.lease_holder());
}
