// Device command tasks: the manual controls as runs, so each leaves a run directory, reports
// progress and can be cancelled (a cancel leaves the stage where it is).
#include <cmath>
#include <limits>

#include <fmt/format.h>

#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::tasks {

namespace pb = semservo::v1;
using core::Errc;
using core::Error;

namespace {

constexpr double kUnset = std::numeric_limits<double>::quiet_NaN();

class DeviceCommandTask final : public Task {
 public:
  using Build = std::function<core::Result<pb::DeviceCommand>(const Params&)>;
  explicit DeviceCommandTask(Build build) : build_(std::move(build)) {}

  core::Status run(TaskContext& ctx) override {
    auto cmd = build_(ctx.params());
    if (!cmd) return cmd.error();
    std::uint32_t step = 0;
    auto on_step = [&](double v) {
      Progress p;
      p.iteration = ++step;
      p.metrics["commanded"] = v;
      ctx.progress(p);
    };
    const double rate = ctx.params().has("rate_v_per_s") ? ctx.params().number("rate_v_per_s") : 0;
    auto r = execute_device_command(ctx.devices(), *cmd, &ctx.cancel(), on_step, rate);
    if (!r) {
      // Record where a cancelled or failed motion left the device.
      pb::DeviceCommand read;
      read.set_device(cmd->device());
      read.set_action("read");
      if (auto now = execute_device_command(ctx.devices(), read, nullptr)) record(ctx, *now);
      return r.error();
    }
    record(ctx, *r);
    return {};
  }

 private:
  static void record(TaskContext& ctx, const pb::DeviceReply& r) {
    const auto& d = r.device();
    static const char* kAxis[] = {"x", "y", "z"};
    for (int i = 0; i < d.position_size() && i < 3; ++i) {
      ctx.result_metric(fmt::format("{}_{}", kAxis[i], d.unit()), d.position(i));
    }
    if (d.device() == "gripper") ctx.result_metric("force_un", r.reading());
    ctx.result_info("device", d.driver());
    ctx.result_info("enabled", d.enabled() ? "true" : "false");
  }
  Build build_;
};

TaskInfo device_task(std::string name, std::string description, bool moves,
                     std::vector<ParamSpec> params, DeviceCommandTask::Build build) {
  TaskInfo t;
  t.name = std::move(name);
  t.description = std::move(description);
  t.moves_hardware = moves;
  t.reads_devices = !moves;
  t.params = std::move(params);
  t.make = [build] { return std::make_unique<DeviceCommandTask>(build); };
  return t;
}

pb::DeviceCommand command(const char* device, const char* action) {
  pb::DeviceCommand c;
  c.set_device(device);
  c.set_action(action);
  return c;
}

/// Reads the force sensor at a fixed interval (APROS3's force reading).
class GripperForceTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const auto n = ctx.params().integer("samples");
    const auto dt = std::chrono::milliseconds(ctx.params().integer("interval_ms"));
    double sum = 0, mn = INFINITY, mx = -INFINITY;
    ctx.plot({"force", "gripper force", "t_s", {"force_un"}, "time (s)", "force (uN)", {}});
    for (std::int64_t i = 0; i < n; ++i) {
      if (i > 0 && ctx.cancel().sleep_for(dt)) return ctx.check();
      auto r = execute_device_command(ctx.devices(), command("gripper", "force"), nullptr);
      if (!r) return r.error();
      Progress p;
      p.iteration = static_cast<std::uint32_t>(i + 1);
      p.metrics["force_un"] = r->reading();
      p.fraction = static_cast<double>(i + 1) / static_cast<double>(n);
      ctx.progress(p);
      sum += r->reading();
      mn = std::min(mn, r->reading());
      mx = std::max(mx, r->reading());
    }
    ctx.result_metric("force_un", sum / static_cast<double>(n));
    ctx.result_metric("force_min_un", mn);
    ctx.result_metric("force_max_un", mx);
    return {};
  }
};

}  // namespace

core::Status register_device_tasks(TaskRegistry& reg) {
  auto axis = [](const char* n, const char* what) {
    return number_param(n, kUnset, -1e6, 1e6, "V or um", what);
  };
  if (auto st = reg.add(device_task(
          "stage-move",
          "move the piezo stage to axis voltages (or micrometres); cancel stops it where it is",
          true,
          {axis("x", "x axis target (NaN: leave)"), axis("y", "y axis target (NaN: leave)"),
           axis("z", "z axis target (NaN: leave)"),
           text_param("unit", "V", {"V", "um"}, "unit of x, y, z"),
           flag_param("relative", false, "targets are offsets from the current position"),
           number_param("rate_v_per_s", 0, 0, 10000, "V/s",
                        "slew-rate limit for volt moves (0: driver speed)")},
          [](const Params& p) -> core::Result<pb::DeviceCommand> {
            auto c = command("stage", "move");
            c.set_unit(p.text("unit"));
            c.set_relative(p.flag("relative"));
            for (const char* k : {"x", "y", "z"}) c.add_values(p.number(k));
            while (c.values_size() > 0 && std::isnan(c.values(c.values_size() - 1)))
              c.mutable_values()->RemoveLast();
            if (c.values_size() == 0)
              return Error(Errc::invalid_argument, "stage-move needs at least one of x, y, z");
            return c;
          })))
    return st;
  if (auto st = reg.add(device_task("stage-read", "read the stage's axis voltages", false, {},
                                    [](const Params&) -> core::Result<pb::DeviceCommand> {
                                      return command("stage", "read");
                                    })))
    return st;
  if (auto st = reg.add(device_task(
          "manipulator-move", "move the micromanipulator by coarse steps per axis", true,
          {integer_param("x", 0, -100000, 100000, "steps", "x axis steps"),
           integer_param("y", 0, -100000, 100000, "steps", "y axis steps"),
           integer_param("z", 0, -100000, 100000, "steps", "z axis steps")},
          [](const Params& p) -> core::Result<pb::DeviceCommand> {
            auto c = command("manipulator", "move");
            for (const char* k : {"x", "y", "z"}) c.add_values(static_cast<double>(p.integer(k)));
            return c;
          })))
    return st;
  if (auto st = reg.add(device_task("manipulator-speed",
                                    "set the micromanipulator step amplitude per axis", true,
                                    {integer_param("x", 40, 1, 80, "", "x amplitude"),
                                     integer_param("y", 40, 1, 80, "", "y amplitude"),
                                     integer_param("z", 40, 1, 80, "", "z amplitude")},
                                    [](const Params& p) -> core::Result<pb::DeviceCommand> {
                                      auto c = command("manipulator", "speed");
                                      for (const char* k : {"x", "y", "z"})
                                        c.add_values(static_cast<double>(p.integer(k)));
                                      return c;
                                    })))
    return st;
  if (auto st = reg.add(device_task(
          "gripper-open", "open the gripper jaws", true,
          {number_param("opening_um", kUnset, 0, 1000, "um", "jaw opening (NaN: fully open)")},
          [](const Params& p) -> core::Result<pb::DeviceCommand> {
            auto c = command("gripper", "open");
            if (!std::isnan(p.number("opening_um"))) c.add_values(p.number("opening_um"));
            return c;
          })))
    return st;
  if (auto st = reg.add(device_task("gripper-close", "close the gripper jaws", true, {},
                                    [](const Params&) -> core::Result<pb::DeviceCommand> {
                                      return command("gripper", "close");
                                    })))
    return st;
  TaskInfo force;
  force.name = "gripper-force";
  force.description = "read the gripper's force sensor at a fixed interval";
  force.reads_devices = true;
  force.params = {integer_param("samples", 10, 1, 100000, "", "number of readings"),
                  integer_param("interval_ms", 100, 0, 60000, "ms", "time between readings")};
  force.make = [] { return std::make_unique<GripperForceTask>(); };
  return reg.add(std::move(force));
}

}  // namespace semservo::tasks
