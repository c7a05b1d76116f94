// Manual device commands on the hub: the same code serves the DeviceCommand message, the
// dashboard's manual controls and the stage-/gripper-/manipulator- tasks.
#include <algorithm>
#include <cmath>
#include <thread>

#include <fmt/format.h>

#include "semservo/hw/gripper.hpp"
#include "semservo/hw/manipulator.hpp"
#include "semservo/hw/stage.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::tasks {

namespace pb = semservo::v1;
using core::Errc;
using core::Error;

namespace {

void fill_common(const hw::Device& d, const std::string& kind, pb::DeviceStatus& s) {
  s.set_device(kind);
  s.set_driver(d.name());
  s.set_connected(d.state() != hw::DeviceState::disconnected);
  s.set_enabled(d.state() == hw::DeviceState::enabled);
}

/// The stage's state and positions. `read_error`, when given, receives the first failed reading
/// (that axis then shows NaN); a device command passes it so a garbled or missing reply is
/// answered with the driver's error instead of a reply that looks fine.
pb::DeviceStatus stage_status(hw::PiezoStage& st, core::Status* read_error = nullptr) {
  pb::DeviceStatus s;
  fill_common(st, "stage", s);
  s.set_unit("V");
  if (s.connected()) {
    for (int a = 0; a < st.axis_count(); ++a) {
      auto v = st.voltage_v(a);
      if (!v && read_error != nullptr && !*read_error) *read_error = v.error();
      s.add_position(v ? *v : NAN);
    }
  }
  for (int a = 0; a < st.axis_count(); ++a) {
    s.add_limits_min(st.limits_v(a).min_v);
    s.add_limits_max(st.limits_v(a).max_v);
    s.add_hardware_min(st.hardware_limits_v(a).min_v);
    s.add_hardware_max(st.hardware_limits_v(a).max_v);
    s.add_limits_min_um(st.limits_um(a).min_um);
    s.add_limits_max_um(st.limits_um(a).max_um);
  }
  return s;
}

pb::DeviceStatus manipulator_status(hw::Manipulator& m, core::Status* read_error = nullptr) {
  pb::DeviceStatus s;
  fill_common(m, "manipulator", s);
  s.set_unit("steps");
  if (s.connected()) {
    if (auto c = m.counters()) {
      for (int a = 0; a < m.axis_count() && a < 3; ++a)
        s.add_position(static_cast<double>((*c)[a]));
    } else if (read_error != nullptr && !*read_error) {
      *read_error = c.error();
    }
  }
  return s;
}

/// The reply to a device command whose action went through: fails when the read-back failed.
core::Result<pb::DeviceReply> finish_reply(pb::DeviceReply reply, const std::string& action,
                                           const core::Status& read_error) {
  if (!read_error) return reply;
  if (action == "read" || action.empty()) return read_error;
  return Error(
      read_error.code == make_error_code(Errc::timeout) ? Errc::timeout : Errc::unavailable,
      fmt::format("{} done, but the state cannot be read back: {}", action, read_error.message()));
}

pb::DeviceStatus gripper_status(hw::Gripper& g) {
  pb::DeviceStatus s;
  fill_common(g, "gripper", s);
  s.set_unit("um");
  s.add_position(g.commanded_opening_um());
  s.add_limits_min(0);
  s.add_limits_max(g.max_opening_um());
  return s;
}

core::Status need_enabled(const hw::Device& d, const std::string& action) {
  if (d.state() == hw::DeviceState::enabled) return {};
  return Error(Errc::failed_precondition, fmt::format("{}: cannot {} while {} (enable it first)",
                                                      d.name(), action, to_string(d.state())));
}

core::Status lifecycle(hw::Device& d, const std::string& action) {
  if (action == "enable") {
    if (d.state() == hw::DeviceState::disconnected) {
      if (auto st = d.connect()) return st;
    }
    return d.enable();
  }
  if (action == "disable") return d.disable();
  if (action == "connect") return d.connect();
  return Error(Errc::invalid_argument, "unknown action");
}

bool is_lifecycle(const std::string& a) {
  return a == "enable" || a == "disable" || a == "connect";
}

/// Errc::cancelled with the reason once `cancel` (if any) is cancelled, else ok.
core::Status check_cancel(const CancelToken* cancel) {
  if (cancel != nullptr && cancel->cancelled()) return Error(Errc::cancelled, cancel->reason());
  return {};
}

/// Moves one stage axis in steps no larger than the driver's per-command limit, checking cancel
/// between steps so a cancel leaves the stage where it is.
core::Status move_axis_v(hw::PiezoStage& st, std::unique_lock<std::mutex>& lock, int axis,
                         double target_v, const CancelToken* cancel,
                         const std::function<void(double)>& on_step, double rate_v_per_s) {
  auto cur = st.voltage_v(axis);
  if (!cur) return cur.error();
  const auto lim = st.limits_v(axis);
  if (target_v < lim.min_v || target_v > lim.max_v) {
    return Error(Errc::out_of_range,
                 fmt::format("{}: axis {} target {:.3f} V is outside [{}, {}] V", st.name(), axis,
                             target_v, lim.min_v, lim.max_v));
  }
  const double step = std::max(0.1, std::min(lim.max_step_v, 2.0));
  double v = *cur;
  while (std::fabs(target_v - v) > 1e-9) {
    if (auto s = check_cancel(cancel)) return s;
    double next =
        std::fabs(target_v - v) <= step ? target_v : v + std::copysign(step, target_v - v);
    // Other users (reads, the dashboard) get the devices between steps.
    lock.unlock();
    bool cancelled = false;
    if (rate_v_per_s > 0) {
      const auto dt = std::chrono::duration<double>(std::fabs(next - v) / rate_v_per_s);
      const auto ns = std::chrono::duration_cast<std::chrono::nanoseconds>(dt);
      cancelled =
          cancel != nullptr ? cancel->sleep_for(ns) : (std::this_thread::sleep_for(ns), false);
    }
    lock.lock();
    if (cancelled || (cancel != nullptr && cancel->cancelled()))
      return Error(Errc::cancelled, cancel->reason());
    auto r = st.set_voltage_v(axis, next);
    if (!r) return r.error();
    v = next;
    if (on_step) on_step(v);
  }
  return {};
}

}  // namespace

core::Result<std::string> narrow_to_stage_limits(const hw::PiezoStage& stage,
                                                 std::initializer_list<int> axes, double& min_v,
                                                 double& max_v) {
  double lo = -INFINITY, hi = INFINITY;
  for (int a : axes) {
    lo = std::max(lo, stage.limits_v(a).min_v);
    hi = std::min(hi, stage.limits_v(a).max_v);
  }
  std::string note;
  if (min_v < lo || max_v > hi) {
    const double new_min = std::clamp(min_v, lo, hi), new_max = std::clamp(max_v, lo, hi);
    if (!(new_min < new_max)) {
      return Error(
          Errc::out_of_range,
          fmt::format(
              "min_v..max_v [{}, {}] V lies outside the stage's installation limits [{}, {}] V "
              "([devices] stage_min_v/stage_max_v of the control server)",
              min_v, max_v, lo, hi));
    }
    note = fmt::format(
        "min_v..max_v [{}, {}] V narrowed to [{}, {}] V: the stage's installation limits "
        "([devices] stage_min_v/stage_max_v) are [{}, {}] V and a task cannot widen them",
        min_v, max_v, new_min, new_max, lo, hi);
    min_v = new_min;
    max_v = new_max;
  }
  // The driver commands whole millivolts: a bound between two would let a clamped command round
  // just outside the task's range. Round the range inward instead.
  const double lo_mv = std::ceil(min_v * 1000.0 - 1e-6), hi_mv = std::floor(max_v * 1000.0 + 1e-6);
  if (lo_mv < hi_mv) {
    min_v = lo_mv / 1000.0;
    max_v = hi_mv / 1000.0;
  }
  return note;
}

std::vector<pb::DeviceStatus> read_device_status(DeviceHub& hub) {
  auto lock = hub.lock();
  std::vector<pb::DeviceStatus> out;
  if (hub.stage() != nullptr) out.push_back(stage_status(*hub.stage()));
  if (hub.manipulator() != nullptr) out.push_back(manipulator_status(*hub.manipulator()));
  if (hub.gripper() != nullptr) out.push_back(gripper_status(*hub.gripper()));
  return out;
}

namespace {

/// What every device's action gets.
struct CommandEnv {
  const pb::DeviceCommand& cmd;
  std::unique_lock<std::mutex>& lock;
  const CancelToken* cancel;
  const std::function<void(double)>& on_step;
  double rate_v_per_s;

  const std::string& action() const { return cmd.action(); }
  bool is_read() const { return cmd.action() == "read" || cmd.action().empty(); }
  core::Error unknown(const char* actions) const {
    return Error(Errc::invalid_argument, fmt::format("{} has no action '{}' (actions: {})",
                                                     cmd.device(), cmd.action(), actions));
  }
};

core::Status stage_move(hw::PiezoStage& st, const CommandEnv& env) {
  const auto& cmd = env.cmd;
  if (auto s = need_enabled(st, "move")) return s;
  if (cmd.values_size() == 0 || cmd.values_size() > st.axis_count()) {
    return Error(Errc::invalid_argument, fmt::format("stage move needs 1 to {} axis values, got {}",
                                                     st.axis_count(), cmd.values_size()));
  }
  const std::string unit = cmd.unit().empty() ? "V" : cmd.unit();
  if (unit != "V" && unit != "um") {
    return Error(Errc::invalid_argument, fmt::format("stage move unit '{}' (use V or um)", unit));
  }
  for (int ax = 0; ax < cmd.values_size(); ++ax) {
    double v = cmd.values(ax);
    if (std::isnan(v)) continue;  // NaN leaves the axis alone
    if (unit == "V") {
      double target = v;
      if (cmd.relative()) {
        auto cur = st.voltage_v(ax);
        if (!cur) return cur.error();
        target += *cur;
      }
      if (auto s = move_axis_v(st, env.lock, ax, target, env.cancel, env.on_step, env.rate_v_per_s))
        return s;
    } else {
      if (auto s = check_cancel(env.cancel)) return s;
      double target = v;
      if (cmd.relative()) {
        auto cur = st.position_um(ax);
        if (!cur) return cur.error();
        target += *cur;
      }
      auto r = st.move_to_um(ax, target);
      if (!r) return r.error();
      if (env.on_step) env.on_step(*r);
    }
  }
  return {};
}

/// The devices' own actions (lifecycle() does enable, disable and connect; read does nothing).
core::Status stage_action(hw::PiezoStage& st, const CommandEnv& env, pb::DeviceReply&) {
  if (env.action() == "move") return stage_move(st, env);
  if (!env.is_read()) return env.unknown("read, move, enable, disable");
  return {};
}

core::Status manipulator_action(hw::Manipulator& m, const CommandEnv& env, pb::DeviceReply&) {
  const auto& cmd = env.cmd;
  const std::string& a = env.action();
  if (a == "move") {  // relative coarse steps per axis
    if (auto s = need_enabled(m, "move")) return s;
    if (cmd.values_size() == 0 || cmd.values_size() > m.axis_count()) {
      return Error(Errc::invalid_argument,
                   fmt::format("manipulator move needs 1 to {} step counts", m.axis_count()));
    }
    for (int ax = 0; ax < cmd.values_size(); ++ax) {
      if (auto s = check_cancel(env.cancel)) return s;
      long steps = std::lround(cmd.values(ax));
      if (steps == 0) continue;
      auto r = m.move_steps(ax, steps);
      if (!r) return r.error();
    }
  } else if (a == "speed") {  // step amplitude per axis, 1..80
    for (int ax = 0; ax < cmd.values_size() && ax < m.axis_count(); ++ax) {
      if (auto s = m.set_amplitude(ax, static_cast<int>(std::lround(cmd.values(ax))))) return s;
    }
  } else if (a == "reset") {
    return m.reset_counters();
  } else if (!env.is_read()) {
    return env.unknown("read, move, speed, reset, enable, disable");
  }
  return {};
}

core::Status gripper_action(hw::Gripper& g, const CommandEnv& env, pb::DeviceReply& reply) {
  const auto& cmd = env.cmd;
  const std::string& a = env.action();
  if (a == "open" || a == "close") {
    if (auto s = need_enabled(g, a)) return s;
    double width =
        a == "close" ? 0.0 : (cmd.values_size() > 0 ? cmd.values(0) : g.max_opening_um());
    if (width < 0 || width > g.max_opening_um()) {
      return Error(Errc::out_of_range, fmt::format("{}: opening {} um is outside [0, {}] um",
                                                   g.name(), width, g.max_opening_um()));
    }
    auto r = g.set_opening_um(width);
    if (!r) return r.error();
  } else if (a == "actuate") {
    if (auto s = need_enabled(g, a)) return s;
    if (cmd.values_size() != 1)
      return Error(Errc::invalid_argument, "gripper actuate needs one voltage");
    auto r = g.set_actuation_v(cmd.values(0));
    if (!r) return r.error();
  } else if (a == "force") {
    auto f = g.force_un();
    if (!f) return f.error();
    reply.set_reading(*f);
  } else if (!env.is_read()) {
    return env.unknown("read, open, close, actuate, force, enable, disable");
  }
  return {};
}

/// One command on device `d` (of `kind`): unavailable when it is not configured; a lifecycle
/// action or the device's own, then the reply with the device's state read back.
template <class Device, class Action, class ReadStatus>
core::Result<pb::DeviceReply> command_on(Device* d, const char* kind, const CommandEnv& env,
                                         Action action, ReadStatus read_status) {
  if (d == nullptr) {
    return Error(Errc::unavailable,
                 fmt::format("no {} is configured on this control server", kind));
  }
  pb::DeviceReply reply;
  reply.mutable_status()->set_code(pb::OK);
  if (is_lifecycle(env.action())) {
    if (auto s = lifecycle(*d, env.action())) return s;
  } else if (auto s = action(*d, env, reply)) {
    return s;
  }
  core::Status read_error;
  *reply.mutable_device() = read_status(*d, &read_error);
  return finish_reply(std::move(reply), env.action(), read_error);
}

}  // namespace

core::Result<pb::DeviceReply> execute_device_command(DeviceHub& hub, const pb::DeviceCommand& cmd,
                                                     const CancelToken* cancel,
                                                     const std::function<void(double)>& on_step,
                                                     double rate_v_per_s) {
  auto lock = hub.lock();
  const CommandEnv env{cmd, lock, cancel, on_step, rate_v_per_s};
  if (cmd.device() == "stage")
    return command_on(hub.stage(), "stage", env, stage_action, stage_status);
  if (cmd.device() == "manipulator")
    return command_on(hub.manipulator(), "manipulator", env, manipulator_action,
                      manipulator_status);
  if (cmd.device() == "gripper") {
    return command_on(hub.gripper(), "gripper", env, gripper_action,
                      [](hw::Gripper& g, core::Status*) { return gripper_status(g); });
  }
  return Error(
      Errc::invalid_argument,
      fmt::format("unknown device '{}' (devices: stage, manipulator, gripper)", cmd.device()));
}

}  // namespace semservo::tasks
