#pragma once
// The pick-and-place rig: the task runner in-process on the simulated SEM ("handling" preset,
// virtual clock, frames scanned on demand) with the real drivers on the fake devices: the NV 40/3
// and the MM3A on pseudo-terminals, the FT-G32 on the fake USB-6008, all three acting on the
// World that renders the frames. Only the tests read the World's truth.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <mutex>
#include <string>

#include <fmt/format.h>
#include <catch2/catch.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/fake_mm3a.hpp"
#include "semservo/hw/fake_nv40.hpp"
#include "semservo/hw/ftg32_daq_gripper.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/serial_line.hpp"
#include "semservo/sim/plants.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::pick_test {

namespace fs = std::filesystem;
namespace pb = semservo::v1;
using namespace std::chrono_literals;

/// Frames from the World, each scanned when asked for (virtual clock: the scan takes its
/// simulated time, no wall time), so every frame handed out starts after the last command.
class WorldFrames final : public tasks::FrameSource {
 public:
  explicit WorldFrames(std::shared_ptr<sim::World> w) : world_(std::move(w)) {}
  core::FramePtr latest() override {
    std::lock_guard lk(m_);
    return last_;
  }
  core::Result<core::FramePtr> wait_frame(std::uint64_t after, std::uint64_t min_gen,
                                          std::chrono::milliseconds,
                                          std::stop_token stop) override {
    std::lock_guard lk(m_);
    if (freeze && last_) return repeat_last(after);
    for (int k = 0; k < 64; ++k) {
      if (stop.stop_requested()) return core::Error(core::Errc::cancelled, "cancelled");
      auto f = world_->acquire();
      if (!f) return f.error();
      // A frozen stream repeats the last image exactly (a scanned one always differs by noise).
      // Every command the task sends comes before its next wait for a frame, so nothing may
      // move from the first repeated image on.
      if (last_ && on_first_repeat && cv::norm((*f)->image, last_->image, cv::NORM_L1) == 0) {
        on_first_repeat();
        on_first_repeat = nullptr;
      }
      last_ = *f;
      ++frames_;
      if (last_->header.sequence > after && last_->header.settings_generation >= min_gen)
        return last_;
    }
    return core::Error(core::Errc::timeout, "no frame with the settings asked for");
  }
  core::Result<double> get_param(const std::string& name) override {
    return world_->get_param(name);
  }
  std::uint64_t next_scan_sequence() override { return world_->next_sequence(); }
  core::Result<tasks::ParamChange> set_param(const std::string& name, double v) override {
    if (auto st = world_->set_param(name, v)) return st;
    tasks::ParamChange c;
    c.value = *world_->get_param(name);
    c.effective_from_sequence = world_->next_sequence();
    c.settings_generation = world_->settings_generation();
    return c;
  }
  int frames() const { return frames_; }
  /// Called (on the task's thread) when the first repeated image is scanned or, with `freeze`,
  /// handed out.
  std::function<void()> on_first_repeat;
  /// On demand freeze: from the next wait on, every frame handed out is the last one scanned
  /// again (same scan, same image, a new sequence number), as a stalled scan server would send.
  /// No effect until a first frame was scanned.
  std::atomic<bool> freeze{false};

 private:
  core::FramePtr repeat_last(std::uint64_t after) {
    if (on_first_repeat) {
      on_first_repeat();
      on_first_repeat = nullptr;
    }
    auto f = std::make_shared<core::Frame>(*last_);
    f->header.sequence = std::max(after, last_->header.sequence) + 1;
    last_ = f;
    ++frames_;
    return last_;
  }

  std::shared_ptr<sim::World> world_;
  std::mutex m_;
  core::FramePtr last_;
  int frames_ = 0;
};

/// The gripper's jaws as the World moves them, or, with `stuck`, jaws that ignore the actuation
/// (a gripper that does not close) while the force sensor still reads.
class TestGripperPlant final : public hw::GripperPlant {
 public:
  explicit TestGripperPlant(std::shared_ptr<sim::World> w) : sim_(w), world_(std::move(w)) {}
  void set_actuation_v(double v) override {
    v_ = v;
    if (!stuck) sim_.set_actuation_v(v);
  }
  double actuation_v() const override { return v_; }
  double force_sensor_v() const override { return world_->gripper_force_sensor_v(); }
  std::atomic<bool> stuck{false};

 private:
  sim::SimGripperPlant sim_;
  std::shared_ptr<sim::World> world_;
  std::atomic<double> v_{0};
};

/// Calls `on_call` before each call that reaches the device (tests take the truth there: the
/// moment the task first talks to a device that has stopped answering).
struct DeviceTap {
  std::function<void()> on_call;
  void operator()() const {
    if (on_call) on_call();
  }
};

/// A serial line that reports each write to a tap.
class TappedLine final : public hw::SerialLine {
 public:
  TappedLine(std::unique_ptr<hw::SerialLine> l, std::shared_ptr<DeviceTap> t)
      : line_(std::move(l)), tap_(std::move(t)) {}
  std::string path() const override { return line_->path(); }
  core::Status open() override { return line_->open(); }
  void close() override { line_->close(); }
  bool is_open() const override { return line_->is_open(); }
  core::Status write(std::string_view bytes, std::chrono::milliseconds timeout) override {
    (*tap_)();
    return line_->write(bytes, timeout);
  }
  core::Result<std::string> read_until(char delimiter, std::chrono::milliseconds timeout) override {
    return line_->read_until(delimiter, timeout);
  }
  void discard_input() override { line_->discard_input(); }

 private:
  std::unique_ptr<hw::SerialLine> line_;
  std::shared_ptr<DeviceTap> tap_;
};

/// A DAQ that reports each input and output call to a tap.
class TappedDaq final : public hw::Daq {
 public:
  TappedDaq(std::shared_ptr<hw::Daq> d, std::shared_ptr<DeviceTap> t)
      : daq_(std::move(d)), tap_(std::move(t)) {}
  std::string name() const override { return daq_->name(); }
  core::Status open() override { return daq_->open(); }
  void close() override { daq_->close(); }
  bool is_open() const override { return daq_->is_open(); }
  core::Status write_analog_v(int ch, double v) override {
    (*tap_)();
    return daq_->write_analog_v(ch, v);
  }
  core::Result<double> read_analog_v(int ch) override {
    (*tap_)();
    return daq_->read_analog_v(ch);
  }
  hw::AnalogRangeV ao_range_v() const override { return daq_->ao_range_v(); }
  hw::AnalogRangeV ai_range_v() const override { return daq_->ai_range_v(); }

 private:
  std::shared_ptr<hw::Daq> daq_;
  std::shared_ptr<DeviceTap> tap_;
};

struct RigOptions {
  std::uint64_t seed = 1;
  int size_px = 256;
  /// 2 us: the 7 px parts of a 256 px frame and the substrate's texture stand out of the noise
  /// (at the default 360 ns phase correlation of the substrate barely passes its significance).
  double dwell_ns = 2000;
  std::string handling_toml;   ///< extra lines of the [handling] table
  std::string faults_toml;     ///< lines of the [faults] table
  std::string drift = "none";  ///< the World's drift preset (none, thesis, strong)
};

/// How a run ended, with what the World says about it.
struct Outcome {
  pb::TaskResult result;
  sim::HandlingTruth before, held, after;
  int part = -1;  ///< the part held during the run (-1: none was)
  double placement_error_um = NAN, angle_error_deg = NAN;
  double sim_s = 0, wall_s = 0;
  fs::path run_dir;
  std::string reason() const { return result.status().reason(); }
  bool succeeded() const { return result.state() == pb::TASK_STATE_SUCCEEDED; }
};

class PickPlaceRig {
 public:
  std::shared_ptr<sim::World> world;
  std::unique_ptr<hw::FakeNv40> nv40;
  std::unique_ptr<hw::FakeMm3a> mm3a;
  std::shared_ptr<TestGripperPlant> gripper_plant;
  std::shared_ptr<hw::FakeDaq> daq;  ///< the gripper's DAQ (set_unplugged: it stops answering)
  /// Taps on the manipulator's serial line (each write) and the gripper's DAQ (each call).
  std::shared_ptr<DeviceTap> mm3a_tap = std::make_shared<DeviceTap>(),
                             daq_tap = std::make_shared<DeviceTap>();
  std::unique_ptr<hw::Nv40SerialStage> stage;
  std::unique_ptr<hw::Mm3aSerialManipulator> manipulator;
  std::unique_ptr<hw::FtG32DaqGripper> gripper;
  std::unique_ptr<tasks::DeviceHub> hub;
  std::unique_ptr<WorldFrames> frames;
  tasks::TaskRegistry registry;
  std::unique_ptr<tasks::TaskRunner> runner;
  fs::path dir;

  explicit PickPlaceRig(const RigOptions& o) {
    static int n = 0;
    dir = fs::temp_directory_path() / fmt::format("semservo-it-pick-{}-{}", ::getpid(), ++n);
    fs::remove_all(dir);
    fs::create_directories(dir);
    auto cfg = sim::WorldConfig::from_toml_string(fmt::format(
        "specimen = \"handling\"\nseed = {}\ndrift = \"{}\"\n[handling]\n{}\n[faults]\n{}\n",
        o.seed, o.drift, o.handling_toml, o.faults_toml));
    INFO((cfg.ok() ? "" : cfg.error().message()));
    REQUIRE(cfg.ok());
    auto w = sim::World::create(*cfg);
    REQUIRE(w.ok());
    world = *w;
    REQUIRE_FALSE(world->set_param("width", o.size_px));
    REQUIRE_FALSE(world->set_param("height", o.size_px));
    REQUIRE_FALSE(world->set_param("dwell_ns", o.dwell_ns));
    start_devices();
    frames = std::make_unique<WorldFrames>(world);
    REQUIRE_FALSE(tasks::register_handling_tasks(registry));
    tasks::RunnerOptions ro;
    ro.runs_dir = dir / "runs";
    ro.gate = tasks::quality_gate(ro.quality);
    runner = std::make_unique<tasks::TaskRunner>(registry, frames.get(), hub.get(), ro);
  }
  ~PickPlaceRig() {
    runner.reset();
    std::error_code ec;
    if (!std::getenv("SEMSERVO_PICK_KEEP")) fs::remove_all(dir, ec);
  }

  void start_devices() {
    nv40 = std::make_unique<hw::FakeNv40>(std::make_shared<sim::SimPiezoPlant>(world));
    mm3a = std::make_unique<hw::FakeMm3a>(std::make_shared<sim::SimManipulatorPlant>(world));
    REQUIRE_FALSE(nv40->start());
    REQUIRE_FALSE(mm3a->start());
    stage = std::make_unique<hw::Nv40SerialStage>(hw::make_asio_serial_line(nv40->device_path()));
    manipulator = std::make_unique<hw::Mm3aSerialManipulator>(std::make_unique<TappedLine>(
        hw::make_asio_serial_line(mm3a->device_path(), hw::mm3a_serial_config()), mm3a_tap));
    gripper_plant = std::make_shared<TestGripperPlant>(world);
    daq = std::make_shared<hw::FakeDaq>(gripper_plant);
    gripper = std::make_unique<hw::FtG32DaqGripper>(std::make_shared<TappedDaq>(daq, daq_tap));
    for (hw::Device* d :
         std::initializer_list<hw::Device*>{stage.get(), manipulator.get(), gripper.get()}) {
      auto st = d->connect();
      INFO(st.message());
      REQUIRE_FALSE(st);
      REQUIRE_FALSE(d->enable());
    }
    REQUIRE(gripper->set_opening_um(gripper->max_opening_um()).ok());
    hub = std::make_unique<tasks::DeviceHub>(stage.get(), manipulator.get(), gripper.get());
  }

  /// Runs pick-and-place to its end; `on_progress` sees every progress message (on the task's
  /// thread, between two of its commands).
  Outcome run(const std::map<std::string, tasks::ParamValue>& params = {},
              std::function<void(const pb::TaskProgress&)> on_progress = {}) {
    Outcome out;
    out.before = world->handling_truth();
    const double t_start = world->truth().time_s;
    std::mutex m;
    const int id = runner->watch([&](const pb::Envelope& e) {
      if (!e.has_task_progress()) return;
      const auto& p = e.task_progress();
      if (p.message().rfind("carry:", 0) == 0 && out.held.parts.empty())
        out.held = world->handling_truth();
      if (on_progress) on_progress(p);
      if (std::getenv("SEMSERVO_PICK_VERBOSE")) {
        std::string m;
        for (const auto& [k, v] : p.metrics()) m += fmt::format(" {}={:.3g}", k, v);
        fmt::print("  {}{}\n", p.message(), m);
      }
    });
    pb::TaskRequest req;
    req.set_task("pick-and-place");
    for (const auto& [k, v] : params) tasks::to_proto(v, (*req.mutable_params())[k]);
    const auto t0 = std::chrono::steady_clock::now();
    auto started = runner->start(req, "test");
    INFO((started.ok() ? "" : started.error().message()));
    REQUIRE(started.ok());
    auto r = runner->wait(started->run_id(), 600s);
    REQUIRE(r.has_value());
    runner->unwatch(id);
    out.result = *r;
    out.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    out.after = world->handling_truth();
    out.sim_s = world->truth().time_s - t_start;
    out.run_dir = started->run_dir();
    score(out, params);
    return out;
  }

 private:
  static double number_or(const std::map<std::string, tasks::ParamValue>& p, const char* k,
                          double def) {
    auto it = p.find(k);
    return it == p.end() ? def : std::get<double>(it->second);
  }
  static double fold_quarter_deg(double a) {
    a = std::fmod(a, 90.0);
    if (a > 45) a -= 90;
    if (a <= -45) a += 90;
    return a;
  }

  /// Placement by truth: the held part's displacement on the substrate against the target, and
  /// its final angle against the angle the jaws gave it.
  void score(Outcome& out, const std::map<std::string, tasks::ParamValue>& params) {
    for (const auto& e : out.after.events)
      if (e.kind == "grasp") {
        out.part = e.part;
        break;
      }
    if (out.part < 0 || out.held.parts.empty()) return;
    const auto& b = out.before.parts.at(out.part);
    const auto& a = out.after.parts.at(out.part);
    const double tx = number_or(params, "target_dx_um", 20),
                 ty = number_or(params, "target_dy_um", 0);
    out.placement_error_um = std::hypot(a.x_um - b.x_um - tx, a.y_um - b.y_um - ty);
    const double want = out.held.parts.at(out.part).rotation_deg;
    out.angle_error_deg = std::abs(fold_quarter_deg(a.rotation_deg - want));
  }
};

inline double metric(const pb::TaskResult& r, const std::string& k) {
  auto it = r.metrics().find(k);
  return it == r.metrics().end() ? NAN : it->second;
}

}  // namespace semservo::pick_test
