// Property tests of motion safety through the task runner: over random sequences of user
// commands (stage moves in V and um, absolute and relative, in and far out of range, with NaN
// axes; manipulator moves; manual device commands; cancels; a lease-holding task), every command
// the NV 40/3 driver writes stays inside the configured per-axis limits and step limit, every
// coarse step count stays within the MM3A limit, no two hardware tasks ever run at once, and
// every run ends with a final status. The stage is the real Nv40SerialStage driver talking to a
// scripted amplifier on a StubSerialLine, so the whole chain from request to serial line is
// checked.
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <mutex>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <catch2/catch.hpp>

#include <fstream>

#include <opencv2/core.hpp>

#include "semservo/config/config.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/stub_serial_line.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"
#include "semservo/tasks/service.hpp"

using namespace semservo;
using namespace semservo::tasks;
namespace pb = semservo::v1;
namespace fs = std::filesystem;

namespace {

/// Records every violation seen from any thread.
struct Violations {
  std::mutex m;
  std::vector<std::string> list;
  void add(std::string s) {
    std::lock_guard lk(m);
    if (list.size() < 20) list.push_back(std::move(s));
  }
  std::vector<std::string> get() {
    std::lock_guard lk(m);
    return list;
  }
};

/// A scripted NV 40/3: `set` is silent and remembered, `rk` and `measure` read it back, `ERR?`
/// always answers OK.
std::unique_ptr<hw::StubSerialLine> scripted_nv40(std::array<double, 3> start_v) {
  auto line = std::make_unique<hw::StubSerialLine>();
  auto v = std::make_shared<std::array<double, 3>>(start_v);
  line->responder = [v](const std::string& req) -> std::optional<std::string> {
    if (req == "ERR?") return std::string("ERROR,\"OK. No error.\"");
    if (req.rfind("rk,", 0) == 0) {
      const int a = std::stoi(req.substr(3));
      return fmt::format("rk,{},{:.3f}", a, (*v)[static_cast<std::size_t>(a)]);
    }
    if (req == "measure") return fmt::format("aw,{:.3f},{:.3f},{:.3f}", (*v)[0], (*v)[1], (*v)[2]);
    if (req.rfind("set,", 0) == 0) {
      const auto c = req.find(',', 4);
      (*v)[static_cast<std::size_t>(std::stoi(req.substr(4, c - 4)))] =
          std::stod(req.substr(c + 1));
    }
    return std::nullopt;  // setk, set: silent
  };
  return line;
}

/// A scripted MM3A: counters follow the coarse commands.
std::unique_ptr<hw::StubSerialLine> scripted_mm3a() {
  auto line = std::make_unique<hw::StubSerialLine>();
  line->request_terminator = ';';
  line->reply_terminator = "\r\n";
  auto c = std::make_shared<std::array<long, 3>>();
  line->responder = [c](const std::string& req) -> std::optional<std::string> {
    if (req == "version") return std::string("MM3A controller 1.0");
    if (req == "counterread") return fmt::format("A {} B {} C {}", (*c)[0], (*c)[1], (*c)[2]);
    if (req == "counterreset") c->fill(0);
    if (req.rfind("coarse ", 0) == 0)
      (*c)[static_cast<std::size_t>(req[7] - 'A')] += std::stol(req.substr(9));
    return std::nullopt;
  };
  return line;
}

/// Holds the hardware lease for a while, counting how many hardware tasks are active.
struct LeaseProbe {
  std::atomic<int> active{0};
  std::atomic<int> max_active{0};
  std::atomic<int> runs{0};
};
LeaseProbe* g_probe = nullptr;

class HoldTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const int now = ++g_probe->active;
    ++g_probe->runs;
    int prev = g_probe->max_active.load();
    while (now > prev && !g_probe->max_active.compare_exchange_weak(prev, now)) {
    }
    ctx.cancel().sleep_for(std::chrono::milliseconds(ctx.params().integer("ms")));
    --g_probe->active;
    return ctx.check();
  }
};

/// Frames of one fixed texture with fresh scan times: the servo tasks accept them as fresh and
/// sweep or step the stage (the image does not follow it, so they end Failed or Succeeded
/// without meaning; what matters here is every command they send).
class StillFrames final : public FrameSource {
 public:
  StillFrames() : image_(64, 64, CV_8U) { cv::RNG(7).fill(image_, cv::RNG::UNIFORM, 0, 256); }
  core::FramePtr latest() override {
    std::lock_guard lk(m_);
    return last_;
  }
  core::Result<core::FramePtr> wait_frame(std::uint64_t after, std::uint64_t,
                                          std::chrono::milliseconds, std::stop_token) override {
    std::this_thread::sleep_for(std::chrono::microseconds(300));
    std::lock_guard lk(m_);
    auto f = std::make_shared<core::Frame>();
    f->header.sequence = std::max(seq_, after) + 1;
    seq_ = f->header.sequence;
    f->header.width = f->header.height = 64;
    f->header.bit_depth = 8;
    f->header.pixel_size_nm = 20;
    // Scan times on a real clock: the servo rig waits for scans started after its settle time.
    clock_ns_ =
        std::max(clock_ns_ + 1000,
                 static_cast<std::int64_t>(std::chrono::duration_cast<std::chrono::nanoseconds>(
                                               std::chrono::steady_clock::now().time_since_epoch())
                                               .count()));
    f->header.scan_start_ns = f->header.scan_end_ns = clock_ns_;
    f->image = image_;
    last_ = f;
    return core::FramePtr(f);
  }
  core::Result<double> get_param(const std::string&) override { return 0.0; }
  core::Result<ParamChange> set_param(const std::string&, double v) override {
    return ParamChange{v, seq_ + 1, 0};
  }

 private:
  std::mutex m_;
  cv::Mat image_;
  std::uint64_t seq_ = 0;
  std::int64_t clock_ns_ = 0;
  core::FramePtr last_;
};

pb::TaskRequest request(const std::string& task) {
  pb::TaskRequest r;
  r.set_task(task);
  return r;
}
void set_number(pb::TaskRequest& r, const std::string& k, double v) {
  (*r.mutable_params())[k].set_number(v);
}
void set_integer(pb::TaskRequest& r, const std::string& k, std::int64_t v) {
  (*r.mutable_params())[k].set_integer(v);
}

}  // namespace

TEST_CASE(
    "property: random user commands never drive the stage outside its limits and never run two "
    "motion tasks",
    "[unit][property][tasks]") {
  const auto seed = GENERATE(1u, 2u, 3u);
  CAPTURE(seed);
  std::mt19937_64 rng(seed);
  Violations bad;
  LeaseProbe probe;
  g_probe = &probe;

  const fs::path dir =
      fs::temp_directory_path() / fmt::format("semservo-property-{}-{}", ::getpid(), seed);
  fs::remove_all(dir);

  // Deliberately asymmetric limits, tighter than the amplifier's -20..130 V.
  hw::Nv40Config cfg;
  cfg.limits = {hw::VoltageLimits{-10.0, 100.0, 4.0}, hw::VoltageLimits{0.0, 120.0, 7.5},
                hw::VoltageLimits{5.0, 60.0, 2.0}};
  cfg.reply_timeout = std::chrono::milliseconds(50);
  hw::Nv40SerialStage stage(scripted_nv40({0.0, 10.0, 20.0}), cfg);
  std::array<std::optional<double>, 3> last_set{};
  std::atomic<int> set_commands{0};
  stage.on_command = [&](const std::string& c) {
    // Reads are allowed beside a lease holder (observers are unlimited); motion is not.
    const bool read_only = c.rfind("rk,", 0) == 0 || c == "measure";
    if (probe.active.load() > 0 && !read_only)
      bad.add("stage command while another hardware task holds the lease: " + c);
    if (c.rfind("set,", 0) != 0) return;
    ++set_commands;
    const auto comma = c.find(',', 4);
    const int axis = std::stoi(c.substr(4, comma - 4));
    const double v = std::stod(c.substr(comma + 1));
    if (axis < 0 || axis > 2) {
      bad.add("set on a missing axis: " + c);
      return;
    }
    const auto& lim = cfg.limits[static_cast<std::size_t>(axis)];
    if (!(v >= lim.min_v - 1e-9 && v <= lim.max_v + 1e-9))
      bad.add(fmt::format("'{}' leaves the limits [{}, {}] V", c, lim.min_v, lim.max_v));
    auto& prev = last_set[static_cast<std::size_t>(axis)];
    if (prev && std::abs(v - *prev) > lim.max_step_v + 1e-9)
      bad.add(fmt::format("'{}' steps {} V from {} (limit {} V)", c, std::abs(v - *prev), *prev,
                          lim.max_step_v));
    prev = v;
  };
  REQUIRE_FALSE(stage.connect());
  REQUIRE_FALSE(stage.enable());

  hw::Mm3aConfig mcfg;
  mcfg.max_steps_per_command = 700;
  mcfg.reply_timeout = std::chrono::milliseconds(50);
  hw::Mm3aSerialManipulator manip(scripted_mm3a(), mcfg);
  manip.on_command = [&](const std::string& c) {
    const bool read_only = c.rfind("counterread", 0) == 0 || c.rfind("version", 0) == 0 ||
                           c.rfind("configprint", 0) == 0;
    if (probe.active.load() > 0 && !read_only)
      bad.add("manipulator command while another hardware task holds the lease: " + c);
    if (c.rfind("coarse ", 0) == 0) {
      const long n = std::stol(c.substr(9));
      if (n == 0 || std::labs(n) > mcfg.max_steps_per_command)
        bad.add("coarse step count out of range: " + c);
    }
  };
  REQUIRE_FALSE(manip.connect());
  REQUIRE_FALSE(manip.enable());

  TaskRegistry reg;
  REQUIRE_FALSE(register_device_tasks(reg));
  TaskInfo hold;
  hold.name = "prop-hold";
  hold.description = "holds the hardware lease";
  hold.moves_hardware = true;
  hold.params = {integer_param("ms", 1, 0, 1000, "ms", "how long")};
  hold.make = [] { return std::make_unique<HoldTask>(); };
  REQUIRE_FALSE(reg.add(hold));
  DeviceHub hub(&stage, &manip, nullptr);
  RunnerOptions o;
  o.runs_dir = dir / "runs";
  TaskRunner runner(reg, nullptr, &hub, o);

  std::uniform_int_distribution<int> pick(0, 9);
  std::uniform_real_distribution<double> wide(-400.0, 400.0), frac(0.0, 1.0);
  auto target = [&]() -> double {
    const double r = frac(rng);
    if (r < 0.1) return std::nan("");
    if (r < 0.15) return 1e6 * (frac(rng) < 0.5 ? -1 : 1);  // the parameter range's ends
    return wide(rng);
  };
  std::set<std::string> started;
  int refused_busy = 0, ops = 0;
  for (; ops < 150; ++ops) {
    switch (pick(rng)) {
      case 0:
      case 1:
      case 2: {  // stage-move
        auto r = request("stage-move");
        for (const char* k : {"x", "y", "z"}) set_number(r, k, target());
        if (frac(rng) < 0.3) (*r.mutable_params())["unit"].set_text("um");
        if (frac(rng) < 0.3) (*r.mutable_params())["relative"].set_flag(true);
        if (frac(rng) < 0.3) set_number(r, "rate_v_per_s", 2000.0);
        auto s = runner.start(r, "property");
        if (s)
          started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy)
          ++refused_busy;
        break;
      }
      case 3: {  // manipulator-move
        auto r = request("manipulator-move");
        std::uniform_int_distribution<long> steps(-3000, 3000);
        for (const char* k : {"x", "y", "z"}) set_integer(r, k, steps(rng));
        auto s = runner.start(r, "property");
        if (s)
          started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy)
          ++refused_busy;
        break;
      }
      case 4: {  // a lease holder
        auto r = request("prop-hold");
        set_integer(r, "ms", std::uniform_int_distribution<int>(0, 8)(rng));
        auto s = runner.start(r, "property");
        if (s)
          started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy)
          ++refused_busy;
        break;
      }
      case 5: {  // manual stage command
        pb::DeviceCommand c;
        c.set_device("stage");
        c.set_action("move");
        for (int i = 0; i < 3; ++i) c.add_values(target());
        if (frac(rng) < 0.5) c.set_unit("um");
        c.set_relative(frac(rng) < 0.3);
        (void)runner.device_command(c);
        break;
      }
      case 6: {  // cancel the motion (or a random run)
        if (frac(rng) < 0.5 || started.empty())
          (void)runner.cancel("", "property");
        else
          (void)runner.cancel(
              *std::next(started.begin(), static_cast<long>(rng() % started.size())), "property");
        break;
      }
      case 7: {  // reads are always allowed
        pb::DeviceCommand c;
        c.set_device(frac(rng) < 0.5 ? "stage" : "manipulator");
        c.set_action("read");
        (void)runner.device_command(c);
        break;
      }
      default:
        std::this_thread::sleep_for(
            std::chrono::microseconds(std::uniform_int_distribution<int>(0, 3000)(rng)));
    }
  }
  // Every run ends with a final status.
  for (const auto& id : started) {
    auto res = runner.wait(id, std::chrono::seconds(20));
    REQUIRE(res);
    CAPTURE(id, res->status().reason());
    CHECK((res->state() == pb::TASK_STATE_SUCCEEDED || res->state() == pb::TASK_STATE_FAILED ||
           res->state() == pb::TASK_STATE_CANCELLED));
    if (res->state() == pb::TASK_STATE_FAILED) CHECK_FALSE(res->status().reason().empty());
  }
  CHECK_FALSE(runner.lease_holder());
  for (const auto& v : bad.get()) FAIL_CHECK(v);
  CHECK(probe.max_active.load() <= 1);
  // The sequence really exercised motion and contention.
  CHECK(set_commands.load() > 0);
  CHECK(refused_busy > 0);
  for (int a = 0; a < 3; ++a) {
    auto v = stage.voltage_v(a);
    REQUIRE(v);
    CHECK(*v >= cfg.limits[static_cast<std::size_t>(a)].min_v - 1e-9);
    CHECK(*v <= cfg.limits[static_cast<std::size_t>(a)].max_v + 1e-9);
  }
  g_probe = nullptr;
  fs::remove_all(dir);
}

TEST_CASE(
    "property: no client command or task parameter drives the stage outside the installation "
    "limits of "
    "the control server's TOML",
    "[unit][property][tasks]") {
  const auto seed = GENERATE(11u, 12u, 13u);
  CAPTURE(seed);
  std::mt19937_64 rng(seed);
  Violations bad;
  const fs::path dir =
      fs::temp_directory_path() / fmt::format("semservo-property-limits-{}-{}", ::getpid(), seed);
  fs::remove_all(dir);
  fs::create_directories(dir);

  // y is narrowed twice: 10..120 V, and 60 um of travel from the amplifier's -20 V (= 70 V).
  std::ofstream(dir / "control.toml")
      << "[devices]\nstage = \"nv40\"\nstage_port = \"/dev/unused\"\n"
         "stage_min_v = [-5, 10, 0]\nstage_max_v = [90, 120, 60]\n"
         "stage_max_um = [100, 60, 100]\nstage_max_step_v = [4, 7.5, 2]\n";
  auto cfg = config::load_config((dir / "control.toml").string());
  REQUIRE(cfg);
  const std::array<hw::VoltageLimits, 3> expected{hw::VoltageLimits{-5.0, 90.0, 4.0},
                                                  hw::VoltageLimits{10.0, 70.0, 7.5},
                                                  hw::VoltageLimits{0.0, 60.0, 2.0}};
  // The driver the control server builds from that file (the same function open_devices uses).
  hw::Nv40Config nv = tasks::nv40_config(cfg->devices);
  nv.reply_timeout = std::chrono::milliseconds(50);
  nv.check_errors_after_set = false;
  hw::Nv40SerialStage stage(scripted_nv40({20.0, 40.0, 30.0}), nv);
  for (int a = 0; a < 3; ++a) {
    CHECK(stage.limits_v(a).min_v == Approx(expected[a].min_v));
    CHECK(stage.limits_v(a).max_v == Approx(expected[a].max_v));
    CHECK(stage.limits_v(a).max_step_v == Approx(expected[a].max_step_v));
  }
  std::array<std::optional<double>, 3> last_set{};
  std::atomic<int> set_commands{0};
  std::array<std::atomic<int>, 3> at_min{}, at_max{};
  stage.on_command = [&](const std::string& c) {
    if (c.rfind("set,", 0) != 0) return;
    ++set_commands;
    const auto comma = c.find(',', 4);
    const int axis = std::stoi(c.substr(4, comma - 4));
    const double v = std::stod(c.substr(comma + 1));
    if (axis < 0 || axis > 2) return bad.add("set on a missing axis: " + c);
    const auto& lim = expected[static_cast<std::size_t>(axis)];
    if (!(v >= lim.min_v - 1e-9 && v <= lim.max_v + 1e-9))
      bad.add(
          fmt::format("'{}' leaves the installation limits [{}, {}] V", c, lim.min_v, lim.max_v));
    if (std::abs(v - lim.min_v) < 1e-9) ++at_min[static_cast<std::size_t>(axis)];
    if (std::abs(v - lim.max_v) < 1e-9) ++at_max[static_cast<std::size_t>(axis)];
    auto& prev = last_set[static_cast<std::size_t>(axis)];
    if (prev && std::abs(v - *prev) > lim.max_step_v + 1e-9)
      bad.add(fmt::format("'{}' steps {} V from {} (limit {} V)", c, std::abs(v - *prev), *prev,
                          lim.max_step_v));
    prev = v;
  };
  REQUIRE_FALSE(stage.connect());
  REQUIRE_FALSE(stage.enable());

  TaskRegistry reg;
  REQUIRE_FALSE(register_device_tasks(reg));
  ServoSession servo_session;
  REQUIRE_FALSE(register_servo_tasks(reg, servo_session));
  DeviceHub hub(&stage, nullptr, nullptr);
  StillFrames frames;
  RunnerOptions o;
  o.runs_dir = dir / "runs";
  TaskRunner runner(reg, &frames, &hub, o);

  std::uniform_real_distribution<double> wide(-400.0, 400.0), volts(-20.0, 130.0), frac(0.0, 1.0);
  auto target = [&]() -> double {
    const double r = frac(rng);
    if (r < 0.1) return std::nan("");
    if (r < 0.2) return 1e6 * (frac(rng) < 0.5 ? -1 : 1);
    return wide(rng);
  };
  // A task's own range: anywhere in the parameter's declared -20..130 V, often the whole of it.
  auto task_range = [&](pb::TaskRequest& r) {
    double lo = frac(rng) < 0.4 ? -20.0 : volts(rng), hi = frac(rng) < 0.4 ? 130.0 : volts(rng);
    if (lo > hi) std::swap(lo, hi);
    if (hi - lo < 1) hi = std::min(130.0, lo + 1);
    set_number(r, "min_v", lo);
    set_number(r, "max_v", hi);
    set_integer(r, "settle_ms", 0);
    set_integer(r, "frame_timeout_ms", 500);
    set_number(r, "min_snr_db",
               -100);  // the still texture has no noise to measure: use every frame
  };
  std::set<std::string> started;
  for (int ops = 0; ops < 60; ++ops) {
    pb::TaskRequest r;
    switch (std::uniform_int_distribution<int>(0, 5)(rng)) {
      case 0: {
        r = request("stage-move");
        for (const char* k : {"x", "y", "z"}) set_number(r, k, target());
        if (frac(rng) < 0.4) (*r.mutable_params())["unit"].set_text("um");
        if (frac(rng) < 0.3) (*r.mutable_params())["relative"].set_flag(true);
        break;
      }
      case 1: {
        // A manual command is refused while a task holds the lease; wait for it, so that how
        // many commands run does not depend on how fast the machine runs the tasks.
        for (int i = 0; i < 400 && runner.lease_holder(); ++i)
          std::this_thread::sleep_for(std::chrono::milliseconds(5));
        pb::DeviceCommand c;
        c.set_device("stage");
        c.set_action("move");
        for (int i = 0; i < 3; ++i) c.add_values(target());
        if (frac(rng) < 0.5) c.set_unit("um");
        c.set_relative(frac(rng) < 0.3);
        (void)runner.device_command(c);
        continue;
      }
      case 2: {
        r = request("identify-hysteresis");
        task_range(r);
        double lo = volts(rng), hi = volts(rng);
        if (lo > hi) std::swap(lo, hi);
        if (hi - lo < 1) hi = std::min(130.0, lo + 1);
        set_number(r, "lo_v", frac(rng) < 0.3 ? -20.0 : lo);
        set_number(r, "hi_v", frac(rng) < 0.3 ? 130.0 : hi);
        set_number(r, "step_v", std::uniform_real_distribution<double>(4.0, 50.0)(rng));
        (*r.mutable_params())["axes"].set_text(frac(rng) < 0.5 ? "xy"
                                                               : (frac(rng) < 0.5 ? "x" : "y"));
        break;
      }
      case 3: {
        r = request("calibrate-stage");
        task_range(r);
        set_number(r, "step_um", std::uniform_real_distribution<double>(0.05, 50.0)(rng));
        break;
      }
      case 4: {
        r = request(frac(rng) < 0.5 ? "position-fourier" : "position-photometric");
        task_range(r);
        set_number(r, "start_x_v", volts(rng));
        set_number(r, "start_y_v", volts(rng));
        set_integer(r, "max_iterations", 3);
        break;
      }
      default:
        if (frac(rng) < 0.5) (void)runner.cancel("", "property");
        std::this_thread::sleep_for(
            std::chrono::milliseconds(std::uniform_int_distribution<int>(0, 20)(rng)));
        continue;
    }
    // Wait for the motion lease so most requests run instead of being refused as busy.
    for (int i = 0; i < 400 && runner.lease_holder(); ++i)
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    auto s = runner.start(r, "property");
    if (s) started.insert(s->run_id());
  }
  int ran = 0;
  for (const auto& id : started) {
    auto res = runner.wait(id, std::chrono::seconds(60));
    REQUIRE(res);
    CAPTURE(id, res->status().reason());
    CHECK((res->state() == pb::TASK_STATE_SUCCEEDED || res->state() == pb::TASK_STATE_FAILED ||
           res->state() == pb::TASK_STATE_CANCELLED));
    // What the driver sent is inside the task's own (narrowed) range: it never disowns a command.
    CHECK_THAT(res->status().reason(), !Catch::Contains("reported"));
    ++ran;
  }
  for (const auto& v : bad.get()) FAIL_CHECK(v);
  // The sequence really pushed against the limits: many sets, and each servo axis driven onto
  // both of its installation limits.
  CHECK(ran > 10);
  CHECK(set_commands.load() > 100);
  for (int a = 0; a < 2; ++a) {
    CAPTURE(a);
    CHECK(at_min[a].load() > 0);
    CHECK(at_max[a].load() > 0);
  }
  fs::remove_all(dir);
}

TEST_CASE("a task's min_v/max_v only narrows the installation limits, and saying so",
          "[unit][tasks]") {
  hw::Nv40Config nv;
  nv.limits[0] = {0.0, 100.0, 10.0};
  nv.limits[1] = {10.0, 120.0, 10.0};
  hw::Nv40SerialStage stage(scripted_nv40({20.0, 40.0, 30.0}), nv);
  double lo = -20, hi = 130;
  auto n = narrow_to_stage_limits(stage, {0, 1}, lo, hi);
  REQUIRE(n);
  CHECK(lo == 10.0);
  CHECK(hi == 100.0);
  CHECK_THAT(
      *n, Catch::Contains("narrowed to [10, 100] V") && Catch::Contains("stage_min_v/stage_max_v"));
  lo = 20, hi = 50;  // inside: unchanged, no message
  n = narrow_to_stage_limits(stage, {0, 1}, lo, hi);
  REQUIRE(n);
  CHECK(n->empty());
  CHECK(lo == 20.0);
  CHECK(hi == 50.0);
  lo = 20.0004,
  hi = 49.9996;  // the driver's millivolts: rounded inward, so no command rounds outside
  n = narrow_to_stage_limits(stage, {0, 1}, lo, hi);
  REQUIRE(n);
  CHECK(lo == Approx(20.001).margin(1e-12));
  CHECK(hi == Approx(49.999).margin(1e-12));
  lo = 110, hi = 130;  // nothing left inside
  n = narrow_to_stage_limits(stage, {0, 1}, lo, hi);
  REQUIRE_FALSE(n);
  CHECK_THAT(n.error().message(),
             Catch::Contains("outside the stage's installation limits [10, 100] V"));
}
