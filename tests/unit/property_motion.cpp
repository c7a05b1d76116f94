// Property tests of motion safety through the task runner: over random sequences of user
// commands (stage moves in V and um, absolute and relative, in and far out of range, with NaN
// axes; manipulator moves; manual device commands; cancels; a lease-holding task), every command
// the NV 40/3 driver writes stays inside the configured per-axis limits and step limit, every
// coarse step count stays within the MM3A limit, no two hardware tasks ever run at once, and
// every run ends with a final status. The stage is the real Nv40SerialStage driver talking to a
// scripted amplifier on a StubSerialLine, so the whole chain from request to serial line is checked.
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

#include <catch2/catch.hpp>
#include <fmt/format.h>

#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/stub_serial_line.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"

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
      (*v)[static_cast<std::size_t>(std::stoi(req.substr(4, c - 4)))] = std::stod(req.substr(c + 1));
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
    if (req.rfind("coarse ", 0) == 0) (*c)[static_cast<std::size_t>(req[7] - 'A')] += std::stol(req.substr(9));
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

pb::TaskRequest request(const std::string& task) {
  pb::TaskRequest r;
  r.set_task(task);
  return r;
}
void set_number(pb::TaskRequest& r, const std::string& k, double v) { (*r.mutable_params())[k].set_number(v); }
void set_integer(pb::TaskRequest& r, const std::string& k, std::int64_t v) { (*r.mutable_params())[k].set_integer(v); }

}  // namespace

TEST_CASE("property: random user commands never drive the stage outside its limits and never run two motion tasks",
          "[unit][property][tasks]") {
  const auto seed = GENERATE(1u, 2u, 3u);
  CAPTURE(seed);
  std::mt19937_64 rng(seed);
  Violations bad;
  LeaseProbe probe;
  g_probe = &probe;

  const fs::path dir = fs::temp_directory_path() / fmt::format("semservo-property-{}-{}", ::getpid(), seed);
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
      bad.add(fmt::format("'{}' steps {} V from {} (limit {} V)", c, std::abs(v - *prev), *prev, lim.max_step_v));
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
      if (n == 0 || std::labs(n) > mcfg.max_steps_per_command) bad.add("coarse step count out of range: " + c);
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
      case 0: case 1: case 2: {  // stage-move
        auto r = request("stage-move");
        for (const char* k : {"x", "y", "z"}) set_number(r, k, target());
        if (frac(rng) < 0.3) (*r.mutable_params())["unit"].set_text("um");
        if (frac(rng) < 0.3) (*r.mutable_params())["relative"].set_flag(true);
        if (frac(rng) < 0.3) set_number(r, "rate_v_per_s", 2000.0);
        auto s = runner.start(r, "property");
        if (s) started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy) ++refused_busy;
        break;
      }
      case 3: {  // manipulator-move
        auto r = request("manipulator-move");
        std::uniform_int_distribution<long> steps(-3000, 3000);
        for (const char* k : {"x", "y", "z"}) set_integer(r, k, steps(rng));
        auto s = runner.start(r, "property");
        if (s) started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy) ++refused_busy;
        break;
      }
      case 4: {  // a lease holder
        auto r = request("prop-hold");
        set_integer(r, "ms", std::uniform_int_distribution<int>(0, 8)(rng));
        auto s = runner.start(r, "property");
        if (s) started.insert(s->run_id());
        else if (s.error().code == core::Errc::busy) ++refused_busy;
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
        if (frac(rng) < 0.5 || started.empty()) (void)runner.cancel("", "property");
        else (void)runner.cancel(*std::next(started.begin(), static_cast<long>(rng() % started.size())), "property");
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
        std::this_thread::sleep_for(std::chrono::microseconds(std::uniform_int_distribution<int>(0, 3000)(rng)));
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
