// semservo run | cancel | runs | stage | gripper | manipulator: tasks and manual device control.
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "cli.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/tasks.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/runs/param_value.hpp"
#include "semservo/runs/placement.hpp"
#include "semservo/runs/run_index.hpp"

namespace semservo::cli {

namespace {

using nlohmann::json;
namespace fs = std::filesystem;
namespace pb = semservo::v1;

int fail(const Context& ctx, const core::Error& e) {
  return report_failure(ctx, e, exit_code_for(e));
}

std::atomic<bool> g_interrupted{false};
extern "C" void on_sigint(int) { g_interrupted = true; }

/// The metrics of a pick-and-place progress event worth a line, in this order (the rest follow).
constexpr std::array<std::string_view, 5> kPickPlaceMetrics = {"force_un", "rel_x_um", "rel_y_um",
                                                               "dz_um", "error_um"};

/// A pick-and-place event (metric `phase`): "[d grasp]"; empty for other tasks.
std::string phase_tag(const pb::TaskProgress& p) {
  auto it = p.metrics().find("phase");
  if (p.task() != "pick-and-place" || it == p.metrics().end()) return {};
  auto label = runs::pick_place_phase_label(static_cast<int>(std::lround(it->second)));
  return label.empty() ? std::string() : " [" + label + "]";
}

/// Up to max_items metrics, sorted by name; pick-and-place's force and relative position first.
std::string metrics_text(const pb::TaskProgress& p, std::size_t max_items = 4) {
  std::map<std::string, double> sorted(p.metrics().begin(), p.metrics().end());
  std::vector<std::pair<std::string, double>> order;
  if (p.task() == "pick-and-place") {
    sorted.erase("phase");  // shown as the tag
    for (auto k : kPickPlaceMetrics) {
      if (auto it = sorted.find(std::string(k)); it != sorted.end()) {
        order.emplace_back(*it);
        sorted.erase(it);
      }
    }
  }
  order.insert(order.end(), sorted.begin(), sorted.end());
  std::string s;
  std::size_t n = 0;
  for (const auto& [k, v] : order) {
    if (n++ >= max_items) break;
    s += fmt::format(" {}={:.4g}", k, v);
  }
  return s;
}

/// Progress as a bar on a terminal, plain lines otherwise, JSON lines with --json.
class ProgressPrinter {
 public:
  explicit ProgressPrinter(const Context& ctx)
      : json_(ctx.json), tty_(!ctx.json && ::isatty(STDOUT_FILENO)) {}
  void operator()(const pb::TaskProgress& p) {
    if (json_) {
      std::printf("%s\n",
                  json{{"event", "progress"}, {"progress", json::parse(to_json_string(p, false))}}
                      .dump()
                      .c_str());
      std::fflush(stdout);
      return;
    }
    if (tty_) {
      const int width = 30;
      std::string bar;
      if (p.fraction() >= 0) {
        int filled = static_cast<int>(p.fraction() * width + 0.5);
        bar = fmt::format("[{}{}] {:3.0f}%", std::string(filled, '#'),
                          std::string(width - filled, '.'), p.fraction() * 100);
      } else {
        static const char* kSpin = "|/-\\";
        bar = fmt::format("[{}]", kSpin[spin_++ % 4]);
      }
      std::string line = fmt::format(
          "\r{} {}{} it {}{}{}", bar, p.task(), phase_tag(p), p.iteration(),
          p.frame_sequence() ? fmt::format(" frame {}", p.frame_sequence()) : "", metrics_text(p));
      if (line.size() > 118) line.resize(118);
      std::printf("%-118s", line.c_str());
      std::fflush(stdout);
      drawn_ = true;
      return;
    }
    std::printf("%s %s%s it %u%s%s%s\n", p.run_id().c_str(),
                net::task_state_name(p.state()).c_str(), phase_tag(p).c_str(), p.iteration(),
                p.frame_sequence() ? fmt::format(" frame {}", p.frame_sequence()).c_str() : "",
                metrics_text(p, 8).c_str(),
                p.message().empty() ? "" : (" | " + p.message()).c_str());
    std::fflush(stdout);
  }
  void finish() {
    if (drawn_) std::printf("\n");
    drawn_ = false;
  }

 private:
  bool json_, tty_, drawn_ = false;
  unsigned spin_ = 0;
};

/// What pick-and-place adds to its result: the phase a failure happened in, the placement
/// (placement.json when the run directory is readable here, else the result metrics) and the
/// files a user looks at next.
void print_pick_place(const pb::TaskResult& r) {
  if (r.state() != pb::TASK_STATE_SUCCEEDED) {
    if (auto pr = runs::split_phase_reason(r.status().reason())) {
      std::printf("  %-24s %s: %s\n", "failed in phase",
                  runs::pick_place_phase_label(runs::pick_place_phase_number(pr->first)).c_str(),
                  pr->second.c_str());
    }
  }
  const fs::path dir = r.run_dir();
  std::optional<runs::Placement> placement;
  if (!dir.empty()) {
    auto p = runs::read_placement(dir);
    if (p) {
      placement = *p;
    } else if (p.error().code != core::make_error_code(core::Errc::not_found)) {
      std::printf("  %-24s %s\n", "placement", p.error().message().c_str());
    }
  }
  if (!placement)
    placement = runs::placement_from_metrics({r.metrics().begin(), r.metrics().end()});
  if (placement) std::printf("  %-24s %s\n", "placement", runs::placement_text(*placement).c_str());
  if (dir.empty()) return;
  std::error_code ec;
  if (fs::is_directory(dir / "phases", ec))
    std::printf("  %-24s %s\n", "phase frames", (dir / "phases").string().c_str());
  if (fs::exists(dir / "force.csv", ec))
    std::printf("  %-24s %s\n", "force trace", (dir / "force.csv").string().c_str());
}

int print_result(const Context& ctx, const pb::TaskResult& r) {
  const int code = r.state() == pb::TASK_STATE_SUCCEEDED   ? kOk
                   : r.state() == pb::TASK_STATE_CANCELLED ? kCancelled
                                                           : kFailed;
  if (ctx.json) {
    json ev{{"event", "result"},
            {"ok", code == kOk},
            {"result", json::parse(to_json_string(r, false))}};
    if (r.task() == "pick-and-place") {  // placement.json, when readable here
      ev["placement"] = nullptr;
      if (auto p = runs::read_placement(r.run_dir()); p && !r.run_dir().empty())
        ev["placement"] = runs::to_json(*p);
    }
    std::printf("%s\n", ev.dump().c_str());
    return code;
  }
  std::printf("%s %s: %s (%u frames, %.2f s)\n", r.run_id().c_str(),
              net::task_state_name(r.state()).c_str(), r.status().reason().c_str(), r.frames_used(),
              r.wall_s());
  std::map<std::string, double> m(r.metrics().begin(), r.metrics().end());
  for (const auto& [k, v] : m) std::printf("  %-24s %.6g\n", k.c_str(), v);
  std::map<std::string, std::string> info(r.info().begin(), r.info().end());
  for (const auto& [k, v] : info) std::printf("  %-24s %s\n", k.c_str(), v.c_str());
  if (r.task() == "pick-and-place") print_pick_place(r);
  std::printf("  run directory            %s\n", r.run_dir().c_str());
  if (code != kOk)
    std::fprintf(stderr, "semservo: %s %s: %s\n", r.task().c_str(),
                 net::task_state_name(r.state()).c_str(), r.status().reason().c_str());
  return code;
}

core::Result<client::TaskParams> parse_params(const std::vector<std::string>& kvs) {
  client::TaskParams out;
  for (const auto& kv : kvs) {
    auto eq = kv.find('=');
    if (eq == std::string::npos || eq == 0) {
      return core::Error(core::Errc::invalid_argument,
                         fmt::format("--param '{}': expected NAME=VALUE", kv));
    }
    auto v = runs::guess_value(kv.substr(eq + 1));
    out[kv.substr(0, eq)] = std::visit([](const auto& x) { return client::TaskParam(x); }, v);
  }
  return out;
}

/// Starts a task and (when waiting) follows it to the end; Ctrl-C cancels the run.
int run_task(Context& ctx, const std::string& task, const client::TaskParams& params, bool wait,
             double timeout_s) {
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  client::TaskClient tc(**c);
  auto started = tc.start(task, params);
  if (!started) return fail(ctx, started.error());
  if (ctx.json) {
    std::printf("%s\n", json{{"event", "started"},
                             {"run_id", started->run_id()},
                             {"task", started->task()},
                             {"run_dir", started->run_dir()}}
                            .dump()
                            .c_str());
  } else if (!wait || !::isatty(STDOUT_FILENO)) {
    std::printf("started %s (run directory %s)\n", started->run_id().c_str(),
                started->run_dir().c_str());
  }
  std::fflush(stdout);
  if (!wait) return kOk;
  g_interrupted = false;
  auto old = std::signal(SIGINT, on_sigint);
  ProgressPrinter printer(ctx);
  const auto deadline = std::chrono::steady_clock::now() +
                        std::chrono::duration<double>(timeout_s > 0 ? timeout_s : 1e9);
  bool cancel_sent = false;
  int code = kFailed;
  while (true) {
    auto r = tc.wait(started->run_id(), std::chrono::milliseconds(200), std::ref(printer));
    if (r) {
      printer.finish();
      code = print_result(ctx, *r);
      break;
    }
    if (r.error().code != core::make_error_code(core::Errc::timeout)) {
      printer.finish();
      code = fail(ctx, r.error());
      break;
    }
    if ((g_interrupted || std::chrono::steady_clock::now() > deadline) && !cancel_sent) {
      printer.finish();
      std::fprintf(stderr, "semservo: %s; cancelling %s\n",
                   g_interrupted ? "interrupted" : "timed out", started->run_id().c_str());
      if (auto st = tc.cancel(started->run_id()))
        std::fprintf(stderr, "semservo: cancel: %s\n", st.message().c_str());
      cancel_sent = true;
    }
  }
  std::signal(SIGINT, old);
  return code;
}

/// Sends one device action (read, enable, force...) and prints the device's state.
int device_command(Context& ctx, const std::string& device, const std::string& action) {
  pb::DeviceCommand cmd;
  cmd.set_device(device);
  cmd.set_action(action);
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  client::TaskClient tc(**c);
  auto r = tc.device(cmd);
  if (!r) return fail(ctx, r.error());
  if (ctx.json) {
    std::printf("%s\n", to_json_string(*r, false).c_str());
    return kOk;
  }
  const auto& d = r->device();
  std::printf("%s: %s (%s)\n", d.device().c_str(), d.driver().c_str(),
              d.enabled()     ? "enabled"
              : d.connected() ? "connected, not enabled"
                              : "disconnected");
  static const char* kAxis[] = {"x", "y", "z"};
  for (int i = 0; i < d.position_size(); ++i) {
    std::string limits;
    if (i < d.limits_min_size() && i < d.limits_max_size()) {
      limits = fmt::format("   limits [{:g}, {:g}] {}", d.limits_min(i), d.limits_max(i), d.unit());
      if (i < d.limits_min_um_size() && i < d.limits_max_um_size())
        limits += fmt::format(" = [{:.2f}, {:.2f}] um", d.limits_min_um(i), d.limits_max_um(i));
      if (i < d.hardware_min_size() && i < d.hardware_max_size())
        limits += fmt::format("   (amplifier range [{:g}, {:g}] {})", d.hardware_min(i),
                              d.hardware_max(i), d.unit());
    }
    std::printf("  %s %10.4f %s%s\n", i < 3 ? kAxis[i] : "?", d.position(i), d.unit().c_str(),
                limits.c_str());
  }
  if (cmd.action() == "force") std::printf("  force %10.4f uN\n", r->reading());
  return kOk;
}

/// Per-axis integer task parameters x, y, z from CLI values (steps, amplitudes).
client::TaskParams axis_integers(const std::vector<double>& values) {
  client::TaskParams p;
  static const char* kAxis[] = {"x", "y", "z"};
  for (std::size_t i = 0; i < values.size(); ++i)
    p[kAxis[i]] = static_cast<std::int64_t>(std::lround(values[i]));
  return p;
}

fs::path runs_root(const Context& ctx, const std::string& dir) {
  if (!dir.empty()) return dir;
  return ctx.config.runs.dir;
}

int runs_list(Context& ctx, const std::string& dir, std::size_t limit) {
  const fs::path root = runs_root(ctx, dir);
  if (!fs::is_directory(root))
    return fail(
        ctx, core::Error(core::Errc::not_found, fmt::format("no runs folder {}", root.string())));
  auto runs = runs::list_runs(root);
  if (ctx.json) {
    json arr = json::array();
    for (std::size_t i = 0; i < runs.size() && i < limit; ++i) {
      const auto& r = runs[i];
      arr.push_back({{"run_id", r.run_id}, {"path", r.path.string()}, {"summary", r.summary}});
    }
    std::printf("%s\n", arr.dump().c_str());
    return kOk;
  }
  std::printf("%-44s %-20s %-10s %7s %8s\n", "RUN", "TASK", "STATE", "FRAMES", "SECONDS");
  for (std::size_t i = 0; i < runs.size() && i < limit; ++i) {
    const auto& r = runs[i];
    const auto& s = r.summary;
    std::string task = r.params.is_object() ? r.params.value("task", "?") : "?";
    if (s.is_object()) {
      std::printf("%-44s %-20s %-10s %7d %8.2f\n", r.run_id.c_str(), task.c_str(),
                  s.value("state", "?").c_str(), s.value("frames_used", 0), s.value("wall_s", 0.0));
    } else {
      std::printf("%-44s %-20s %-10s %7s %8s\n", r.run_id.c_str(), task.c_str(), "running?", "-",
                  "-");
    }
  }
  if (runs.empty()) std::printf("(no runs under %s)\n", root.string().c_str());
  return kOk;
}

int runs_show(Context& ctx, const std::string& dir, const std::string& id) {
  auto r = runs::find_run(runs_root(ctx, dir), id);
  if (!r) return fail(ctx, r.error());
  if (ctx.json) {
    std::printf("%s\n", json{{"run_id", r->run_id},
                             {"path", r->path.string()},
                             {"params", r->params},
                             {"summary", r->summary}}
                            .dump()
                            .c_str());
    return kOk;
  }
  std::printf("run        %s\nfolder     %s\n", r->run_id.c_str(), r->path.string().c_str());
  if (r->params.is_object()) {
    std::printf("task       %s\nstarted    %s\nparameters %s\n",
                r->params.value("task", "?").c_str(), r->params.value("started", "?").c_str(),
                r->params["params"].dump().c_str());
  }
  const auto& s = r->summary;
  if (!s.is_object()) {
    std::printf(
        "state      no summary yet (still running, or the daemon stopped during the run)\n");
    return kOk;
  }
  std::printf("state      %s: %s\nframes     %d\nseconds    %.2f\n", s.value("state", "?").c_str(),
              s["status"].value("reason", "").c_str(), s.value("frames_used", 0),
              s.value("wall_s", 0.0));
  if (s.contains("metrics")) {
    for (const auto& [k, v] : s["metrics"].items())
      std::printf("  %-24s %s\n", k.c_str(), v.dump().c_str());
  }
  if (s.contains("info")) {
    for (const auto& [k, v] : s["info"].items())
      std::printf("  %-24s %s\n", k.c_str(), v.get<std::string>().c_str());
  }
  for (const char* what : {"frames", "plots"}) {
    if (s.contains(what)) {
      for (const auto& f : s[what])
        std::printf("%-10s %s\n", what, (r->path / f.get<std::string>()).string().c_str());
    }
  }
  if (fs::exists(r->path / "iterations.csv"))
    std::printf("iterations %s\n", (r->path / "iterations.csv").string().c_str());
  if (auto p = runs::read_placement(r->path))
    std::printf("placement  %s\n", runs::placement_text(*p).c_str());
  if (fs::exists(r->path / "force.csv"))
    std::printf("force      %s\n", (r->path / "force.csv").string().c_str());
  if (fs::is_directory(r->path / "phases")) {
    std::vector<fs::path> phases;
    for (const auto& e : fs::directory_iterator(r->path / "phases")) phases.push_back(e.path());
    std::sort(phases.begin(), phases.end());
    for (const auto& f : phases) std::printf("phase      %s\n", f.string().c_str());
  }
  return kOk;
}

}  // namespace

void add_task_commands(CLI::App& app, Context& ctx) {
  // semservo run TASK [--param k=v ...] [--wait]
  static std::string task;
  static std::vector<std::string> params;
  static bool wait = false;
  static double timeout_s = 0;
  auto* run = app.add_subcommand("run", "start a task on the control server");
  run->add_option("task", task,
                  "task name, e.g. quality-monitor, autofocus, stage-move, pick-and-place")
      ->required();
  run->footer(
      "Examples:\n"
      "  semservo run autofocus --wait\n"
      "  semservo run pick-and-place -p target_dx_um=20 -p target_dy_um=0 -p grip_force_un=4 "
      "--wait\n"
      "    phases a locate, b align, c approach, d grasp, e carry, f release, g verify; the "
      "result\n"
      "    prints the placement and, on failure, the phase and reason "
      "(docs/tasks-handling.md)");
  run->add_option("-p,--param", params, "task parameter NAME=VALUE (repeatable)");
  run->add_flag("-w,--wait", wait, "follow the run to its end (Ctrl-C cancels it)");
  run->add_option("--timeout", timeout_s, "cancel the run after this many seconds (with --wait)");
  run->add_flag("--json", ctx.json, "print JSON event lines");
  run->callback([&ctx] {
    auto p = parse_params(params);
    ctx.exit_code = p ? run_task(ctx, task, *p, wait, timeout_s) : fail(ctx, p.error());
  });

  static std::string cancel_id;
  auto* cancel = app.add_subcommand("cancel", "cancel a run (default: the one moving hardware)");
  cancel->add_option("run_id", cancel_id, "run id");
  cancel->callback([&ctx] {
    auto c = open_client(ctx);
    if (!c) {
      ctx.exit_code = fail(ctx, c.error());
      return;
    }
    client::TaskClient tc(**c);
    if (auto st = tc.cancel(cancel_id)) {
      ctx.exit_code = fail(ctx, st);
      return;
    }
    std::printf("cancel requested%s\n", cancel_id.empty() ? "" : (" for " + cancel_id).c_str());
  });

  static std::string runs_dir, show_id;
  static std::size_t limit = 50;
  auto* runs = app.add_subcommand("runs", "list or show run directories");
  runs->require_subcommand(1);
  auto* list = runs->add_subcommand("list", "list runs, newest first");
  list->add_option("--dir", runs_dir,
                   "runs folder (default: [runs] dir of the config, else ./runs)");
  list->add_option("-n,--limit", limit, "at most this many");
  list->add_flag("--json", ctx.json, "print JSON");
  list->callback([&ctx] { ctx.exit_code = runs_list(ctx, runs_dir, limit); });
  auto* show = runs->add_subcommand("show", "show one run's parameters, result, frames and plots");
  show->add_option("run_id", show_id, "run id (or a unique part of it)")->required();
  show->add_option("--dir", runs_dir, "runs folder");
  show->add_flag("--json", ctx.json, "print JSON");
  show->callback([&ctx] { ctx.exit_code = runs_show(ctx, runs_dir, show_id); });

  // Manual control (APROS3's main window): stage, gripper, manipulator.
  static std::vector<double> axes;
  static std::string unit = "V";
  static bool relative = false;
  auto* stage = app.add_subcommand("stage", "piezo stage: read, move, enable, disable");
  stage->require_subcommand(1);
  auto* sread = stage->add_subcommand("read", "axis voltages and limits");
  sread->callback([&ctx] { ctx.exit_code = device_command(ctx, "stage", "read"); });
  auto* smove = stage->add_subcommand(
      "move", "move to axis values X [Y [Z]] (a run: progress, Ctrl-C stops)");
  smove->add_option("values", axes, "target per axis (nan leaves an axis)")
      ->required()
      ->expected(1, 3);
  smove->add_option("--unit", unit, "V or um")->check(CLI::IsMember({"V", "um"}));
  smove->add_flag("--relative", relative, "values are offsets");
  smove->add_flag("--json", ctx.json, "print JSON event lines");
  smove->callback([&ctx] {
    client::TaskParams p{{"unit", unit}, {"relative", relative}};
    static const char* kAxis[] = {"x", "y", "z"};
    for (std::size_t i = 0; i < axes.size(); ++i) p[kAxis[i]] = axes[i];
    ctx.exit_code = run_task(ctx, "stage-move", p, true, 0);
  });
  for (const char* action : {"enable", "disable"}) {
    auto* sub = stage->add_subcommand(action, std::string(action) + " motion");
    sub->callback([&ctx, action] { ctx.exit_code = device_command(ctx, "stage", action); });
  }

  static double opening_um = -1;
  static int samples = 1;
  static int interval_ms = 100;
  auto* gripper = app.add_subcommand("gripper", "microgripper: open, close, force, read");
  gripper->require_subcommand(1);
  auto* gopen = gripper->add_subcommand("open", "open the jaws (default fully)");
  gopen->add_option("opening_um", opening_um, "jaw opening in micrometres");
  gopen->callback([&ctx] {
    client::TaskParams p;
    if (opening_um >= 0) p["opening_um"] = opening_um;
    ctx.exit_code = run_task(ctx, "gripper-open", p, true, 0);
  });
  auto* gclose = gripper->add_subcommand("close", "close the jaws");
  gclose->callback([&ctx] { ctx.exit_code = run_task(ctx, "gripper-close", {}, true, 0); });
  auto* gforce = gripper->add_subcommand("force", "read the force sensor");
  gforce->add_option("-n,--samples", samples, "readings (more than 1: a run with a CSV and plot)")
      ->check(CLI::Range(1, 100000));
  gforce->add_option("--interval-ms", interval_ms, "time between readings")
      ->check(CLI::Range(0, 60000));
  gforce->callback([&ctx] {
    if (samples > 1) {
      ctx.exit_code =
          run_task(ctx, "gripper-force",
                   {{"samples", std::int64_t{samples}}, {"interval_ms", std::int64_t{interval_ms}}},
                   true, 0);
      return;
    }
    ctx.exit_code = device_command(ctx, "gripper", "force");
  });
  auto* gread = gripper->add_subcommand("read", "opening and state");
  gread->callback([&ctx] { ctx.exit_code = device_command(ctx, "gripper", "read"); });

  static std::vector<double> steps;
  auto* manip = app.add_subcommand("manipulator", "micromanipulator: read, move, speed");
  manip->require_subcommand(1);
  auto* mread = manip->add_subcommand("read", "step counters");
  mread->callback([&ctx] { ctx.exit_code = device_command(ctx, "manipulator", "read"); });
  auto* mmove = manip->add_subcommand("move", "coarse steps X Y Z");
  mmove->add_option("steps", steps, "steps per axis")->required()->expected(1, 3);
  mmove->callback(
      [&ctx] { ctx.exit_code = run_task(ctx, "manipulator-move", axis_integers(steps), true, 0); });
  auto* mspeed = manip->add_subcommand("speed", "step amplitude per axis (1..80)");
  mspeed->add_option("amplitudes", steps, "amplitude per axis")->required()->expected(1, 3);
  mspeed->callback([&ctx] {
    ctx.exit_code = run_task(ctx, "manipulator-speed", axis_integers(steps), true, 0);
  });
}

}  // namespace semservo::cli
