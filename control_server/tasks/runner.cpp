#include "semservo/tasks/runner.hpp"

#include <algorithm>
#include <ctime>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "semservo/core/process.hpp"
#include "semservo/proto/task_state.hpp"

namespace semservo::tasks {

namespace pb = semservo::v1;
namespace fs = std::filesystem;
using core::Errc;
using core::Error;

struct TaskRunner::Run {
  std::string id;
  const TaskInfo* info = nullptr;
  Params params;
  std::string who;
  CancelToken token;
  std::optional<RunDir> dir;
  pb::TaskProgress progress;
  std::optional<pb::TaskResult> result;
  bool done = false;  ///< result published to the watchers
  std::thread thread;
  std::chrono::system_clock::time_point started;
};

namespace {

pb::Code code_of(const core::Error& e) {
  if (!e) return pb::OK;
  if (e.code.category() != core::semservo_category()) return pb::INTERNAL;
  switch (static_cast<Errc>(e.code.value())) {
    case Errc::invalid_argument:
      return pb::INVALID_ARGUMENT;
    case Errc::out_of_range:
      return pb::OUT_OF_RANGE;
    case Errc::not_found:
      return pb::NOT_FOUND;
    case Errc::unauthenticated:
      return pb::UNAUTHENTICATED;
    case Errc::permission_denied:
      return pb::PERMISSION_DENIED;
    case Errc::unavailable:
      return pb::UNAVAILABLE;
    case Errc::busy:
      return pb::BUSY;
    case Errc::failed_precondition:
      return pb::FAILED_PRECONDITION;
    case Errc::timeout:
      return pb::DEADLINE_EXCEEDED;
    case Errc::protocol_error:
      return pb::PROTOCOL_ERROR;
    case Errc::cancelled:
      return pb::CANCELLED;
    case Errc::unimplemented:
      return pb::UNIMPLEMENTED;
    default:
      break;
  }
  return pb::INTERNAL;
}

std::string iso_utc(std::chrono::system_clock::time_point t) {
  std::time_t tt = std::chrono::system_clock::to_time_t(t);
  std::tm tm{};
  gmtime_r(&tt, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

}  // namespace

TaskRunner::TaskRunner(const TaskRegistry& registry, FrameSource* frames, DeviceHub* devices,
                       RunnerOptions options)
    : registry_(registry), frames_(frames), devices_(devices), options_(std::move(options)) {}

TaskRunner::~TaskRunner() {
  cancel_all("control server shutting down");
  std::map<std::string, std::shared_ptr<Run>> runs;
  {
    std::lock_guard lock(m_);
    runs = runs_;
  }
  for (auto& [id, r] : runs) {
    if (r->thread.joinable()) r->thread.join();
  }
}

std::string TaskRunner::make_run_id(const std::string& task) {
  auto now = std::chrono::system_clock::now();
  std::time_t tt = std::chrono::system_clock::to_time_t(now);
  std::tm tm{};
  gmtime_r(&tt, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y%m%d-%H%M%S", &tm);
  auto ms =
      std::chrono::duration_cast<std::chrono::milliseconds>(now.time_since_epoch()).count() % 1000;
  return fmt::format("{}{:03d}-{}-{}", buf, ms, task, ++run_counter_);
}

core::Result<pb::TaskStarted> TaskRunner::start(
    const pb::TaskRequest& request, const std::string& who,
    const std::function<void(const std::string&)>& on_created) {
  const TaskInfo* info = registry_.find(request.task());
  if (info == nullptr) {
    std::string names;
    for (const auto* t : registry_.list()) names += (names.empty() ? "" : ", ") + t->name;
    return Error(Errc::not_found,
                 fmt::format("no task '{}' (available: {})", request.task(), names));
  }
  std::map<std::string, ParamValue> given;
  for (const auto& [k, v] : request.params()) given[k] = from_proto(v);
  std::map<std::string, ParamValue> defaults;
  if (auto it = options_.task_defaults.find(info->name); it != options_.task_defaults.end())
    defaults = it->second;
  auto params = resolve_params(info->name, info->params, given, defaults);
  if (!params) return params.error();

  auto run = std::make_shared<Run>();
  std::vector<std::thread> to_join;  // moved out under the lock, so each is joined once
  {
    std::lock_guard lock(m_);
    if (info->moves_hardware && !lease_.empty()) {
      std::string holder = lease_;
      auto it = runs_.find(holder);
      return Error(Errc::busy,
                   fmt::format("hardware is in use by {}{}; cancel it or wait for it to finish",
                               holder == "manual" ? "a manual device command" : "run " + holder,
                               it != runs_.end() ? " (" + it->second->info->name + ")" : ""));
    }
    run->id = make_run_id(info->name);
    run->info = info;
    run->params = std::move(*params);
    run->who = who;
    run->started = std::chrono::system_clock::now();
    auto dir = RunDir::create(options_.runs_dir, run->id);
    if (!dir) return dir.error();
    run->dir = std::move(*dir);
    nlohmann::json pj = {{"run_id", run->id},
                         {"task", info->name},
                         {"description", info->description},
                         {"moves_hardware", info->moves_hardware},
                         {"params", run->params.to_json()},
                         {"requested_by", who},
                         {"started", iso_utc(run->started)},
                         {"software", options_.software}};
    if (auto st = run->dir->write_json("params.json", pj)) return st;
    run->progress.set_run_id(run->id);
    run->progress.set_task(info->name);
    run->progress.set_state(pb::TASK_STATE_RUNNING);
    run->progress.set_fraction(-1);
    run->progress.set_message("started");
    if (info->moves_hardware) lease_ = run->id;
    runs_[run->id] = run;
    // Join the threads of runs that have ended: an exited thread that is never joined keeps its
    // stack, so runs kept for status queries would otherwise hold a stack each.
    for (auto& [rid, r] : runs_) {
      if (r->done && r->thread.joinable()) to_join.push_back(std::move(r->thread));
    }
    // Forget the oldest finished runs beyond the limit.
    while (finished_order_.size() > options_.max_finished_kept) {
      auto it = runs_.find(finished_order_.front());
      if (it != runs_.end()) {
        if (it->second->thread.joinable()) to_join.push_back(std::move(it->second->thread));
        runs_.erase(it);
      }
      finished_order_.erase(finished_order_.begin());
    }
  }
  for (auto& t : to_join) t.join();
  spdlog::info("task {} started as {}{}", info->name, run->id, who.empty() ? "" : " by " + who);
  pb::TaskStarted started;
  started.set_run_id(run->id);
  started.set_task(info->name);
  started.set_run_dir(fs::absolute(run->dir->path()).string());
  if (on_created) on_created(run->id);
  pb::Envelope e;
  *e.mutable_task_progress() = run->progress;
  publish(e);  // watchers see the start before any progress of the run
  {
    std::lock_guard lock(m_);
    run->thread = std::thread([this, run] {
      core::name_this_thread("task");
      execute(run);
    });
  }
  return started;
}

void TaskRunner::execute(std::shared_ptr<Run> run) {
  TaskContext::Env env;
  env.run_id = run->id;
  env.info = run->info;
  env.params = run->params;
  env.cancel = &run->token;
  env.frames = frames_;
  env.devices = run->info->moves_hardware || run->info->reads_devices ? devices_ : nullptr;
  env.run_dir = &*run->dir;
  env.gate = options_.gate;
  env.report = [this, run](const Progress& p) {
    pb::Envelope e;
    {
      std::lock_guard lock(m_);
      auto& pr = run->progress;
      if (!p.metrics.empty() || p.frame_sequence != 0) {
        pr.set_iteration(p.iteration);
        pr.set_frame_sequence(p.frame_sequence);
        pr.mutable_metrics()->clear();
        for (const auto& [k, v] : p.metrics) (*pr.mutable_metrics())[k] = v;
      }
      if (!p.message.empty()) pr.set_message(p.message);
      if (p.fraction >= 0) pr.set_fraction(std::min(1.0, p.fraction));
      *e.mutable_task_progress() = pr;
    }
    publish(e);
  };
  TaskContext ctx(std::move(env));

  core::Status st;
  try {
    auto task = run->info->make();
    st = task->run(ctx);
  } catch (const std::exception& ex) {
    st = Error(Errc::internal, fmt::format("task {} failed: {}", run->info->name, ex.what()));
  }

  // A run whose record could not be written (full disk, no permission) did not succeed, even if
  // the task carried on past the failed write.
  if (!st && ctx.write_error()) st = ctx.write_error();

  pb::TaskState state = pb::TASK_STATE_SUCCEEDED;
  if (st && st.code == make_error_code(Errc::cancelled))
    state = pb::TASK_STATE_CANCELLED;
  else if (st)
    state = pb::TASK_STATE_FAILED;
  else if (run->token.cancelled()) {
    state = pb::TASK_STATE_CANCELLED;
    st = Error(Errc::cancelled, run->token.reason());
  }

  // The run directory: iterations, plots, summary. A failed write fails a run that would
  // otherwise have succeeded; after a failure or cancel it is added to the notes.
  std::vector<std::string> notes, plots;
  auto write_failed = [&](const core::Status& e) {
    if (state == pb::TASK_STATE_SUCCEEDED) {
      state = pb::TASK_STATE_FAILED;
      st = e;
    } else {
      notes.push_back(e.message());
    }
  };
  const fs::path dir = run->dir->path();
  if (ctx.log().size() > 0) {
    if (auto e = ctx.log().write_csv((dir / "iterations.csv").string())) write_failed(e);
  }
  std::vector<PlotRequest> reqs = ctx.plots();
  if (reqs.empty()) {
    for (const auto& name : ctx.log().metric_names()) {
      if (reqs.size() >= 8) break;
      reqs.push_back({name,
                      fmt::format("{}: {}", run->info->name, name),
                      "iteration",
                      {name},
                      "iteration",
                      name,
                      {}});
    }
  }
  for (const auto& pr : reqs) {
    if (ctx.log().size() == 0) break;
    std::vector<PlotSeries> series;
    auto xs = ctx.log().column(pr.x);
    for (const auto& y : pr.y) series.push_back({y, xs, ctx.log().column(y), xs.size() <= 60});
    PlotOptions po{pr.title,  pr.x_label.empty() ? pr.x : pr.x_label, pr.y_label, 800, 500,
                   pr.h_lines};
    const std::string rel = "plots/" + pr.file + ".png";
    if (auto e = write_plot_png((dir / rel).string(), series, po))
      write_failed(e);
    else
      plots.push_back(rel);
  }

  const double wall_s = ctx.elapsed_s();
  const auto finished = std::chrono::system_clock::now();
  auto make_summary = [&] {
    nlohmann::json summary = {
        {"run_id", run->id},
        {"task", run->info->name},
        {"state", pb::task_state_name(state)},
        {"status", {{"code", pb::Code_Name(code_of(st))}, {"reason", st ? st.message() : "ok"}}},
        {"metrics", ctx.metrics()},
        {"info", ctx.info()},
        {"frames_used", ctx.frames_used()},
        {"iterations", ctx.log().size()},
        {"wall_s", wall_s},
        {"started", iso_utc(run->started)},
        {"finished", iso_utc(finished)},
        {"params", run->params.to_json()},
        {"frames", run->dir->frames()},
        {"plots", plots},
        {"notes", notes}};
    for (auto& [k, v] : summary["metrics"].items()) {
      if (v.is_number_float() && !std::isfinite(v.get<double>())) v = nullptr;
    }
    return summary;
  };
  if (auto e = run->dir->write_json("summary.json", make_summary())) {
    spdlog::warn("run {}: {}", run->id, e.message());
    write_failed(e);
  }

  pb::TaskResult result;
  result.set_run_id(run->id);
  result.set_task(run->info->name);
  result.set_state(state);
  result.mutable_status()->set_code(code_of(st));
  result.mutable_status()->set_reason(st ? st.message() : "ok");
  for (const auto& [k, v] : ctx.metrics()) (*result.mutable_metrics())[k] = v;
  for (const auto& [k, v] : ctx.info()) (*result.mutable_info())[k] = v;
  result.set_frames_used(ctx.frames_used());
  result.set_wall_s(wall_s);
  result.set_run_dir(fs::absolute(dir).string());

  pb::Envelope e;
  {
    std::lock_guard lock(m_);
    run->progress.set_state(state);
    if (state == pb::TASK_STATE_SUCCEEDED) run->progress.set_fraction(1.0);
    run->progress.set_message(st ? st.message() : "done");
    run->result = result;
    if (lease_ == run->id) lease_.clear();
    finished_order_.push_back(run->id);
    *e.mutable_task_result() = result;
  }
  spdlog::info("task {} run {} {}: {} ({} frames, {:.2f} s)", run->info->name, run->id,
               pb::task_state_name(state), st ? st.message() : "ok", ctx.frames_used(), wall_s);
  publish(e);
  {
    std::lock_guard lock(m_);
    run->done = true;
  }
  done_cv_.notify_all();
  // A run allocates large short-lived buffers (frames, registration and focus work, 800x500
  // plots) among the small long-lived allocations of the daemon, and glibc keeps the pages they
  // leave free inside its arenas: resident memory crept up run after run while the heap in use
  // stayed flat. Hand them back now that the run's buffers are gone.
  core::release_free_memory();
}

core::Status TaskRunner::cancel(const std::string& run_id, const std::string& who) {
  std::shared_ptr<Run> run;
  {
    std::lock_guard lock(m_);
    std::string id = run_id;
    if (id.empty()) {
      if (lease_.empty() || lease_ == "manual") {
        // No hardware task: cancel the only running run, if there is exactly one.
        std::vector<std::string> running;
        for (const auto& [rid, r] : runs_) {
          if (!r->result) running.push_back(rid);
        }
        if (running.size() != 1) {
          return Error(
              running.empty() ? Errc::not_found : Errc::invalid_argument,
              running.empty()
                  ? std::string("no task is running")
                  : fmt::format("{} tasks are running; say which run to cancel", running.size()));
        }
        id = running.front();
      } else {
        id = lease_;
      }
    }
    auto it = runs_.find(id);
    if (it == runs_.end()) return Error(Errc::not_found, fmt::format("no run '{}'", id));
    run = it->second;
    if (run->result) {
      return Error(Errc::failed_precondition, fmt::format("run {} has already finished", id));
    }
  }
  spdlog::info("run {} cancel requested{}", run->id, who.empty() ? "" : " by " + who);
  run->token.cancel(who.empty() ? "cancelled by user" : "cancelled by " + who);
  return {};
}

void TaskRunner::cancel_all(const std::string& reason) {
  std::vector<std::shared_ptr<Run>> runs;
  {
    std::lock_guard lock(m_);
    for (auto& [id, r] : runs_) {
      if (!r->result) runs.push_back(r);
    }
  }
  for (auto& r : runs) r->token.cancel(reason);
}

pb::TaskStatusReply TaskRunner::status(const std::string& run_id) const {
  pb::TaskStatusReply reply;
  std::lock_guard lock(m_);
  std::vector<std::shared_ptr<Run>> runs;
  for (const auto& [id, r] : runs_) {
    if (run_id.empty() || id == run_id) runs.push_back(r);
  }
  std::stable_sort(runs.begin(), runs.end(), [](const auto& a, const auto& b) {
    if (!a->result != !b->result) return !a->result;  // running first
    return a->id > b->id;
  });
  for (const auto& r : runs) *reply.add_runs() = r->progress;
  return reply;
}

std::optional<pb::TaskResult> TaskRunner::result(const std::string& run_id) const {
  std::lock_guard lock(m_);
  auto it = runs_.find(run_id);
  if (it == runs_.end() || !it->second->result) return std::nullopt;
  return it->second->result;
}

std::optional<pb::TaskResult> TaskRunner::wait(const std::string& run_id,
                                               std::chrono::milliseconds timeout) {
  std::unique_lock lock(m_);
  done_cv_.wait_for(lock, timeout, [&] {
    auto it = runs_.find(run_id);
    return it == runs_.end() || it->second->done;
  });
  auto it = runs_.find(run_id);
  if (it == runs_.end() || !it->second->result) return std::nullopt;
  return it->second->result;
}

int TaskRunner::watch(Watcher w) {
  std::lock_guard lock(watchers_m_);
  int id = next_watcher_++;
  watchers_[id] = std::move(w);
  return id;
}

void TaskRunner::unwatch(int id) {
  std::lock_guard lock(watchers_m_);
  watchers_.erase(id);
}

void TaskRunner::publish(const pb::Envelope& e) {
  std::lock_guard lock(watchers_m_);
  for (auto& [id, w] : watchers_) w(e);
}

std::optional<std::string> TaskRunner::lease_holder() const {
  std::lock_guard lock(m_);
  if (lease_.empty()) return std::nullopt;
  return lease_;
}

std::optional<std::string> TaskRunner::imaging_holder() const {
  std::lock_guard lock(m_);
  auto it = runs_.find(lease_);
  if (it == runs_.end() || !it->second->info->holds_imaging) return std::nullopt;
  return fmt::format("run {} ({})", it->first, it->second->info->name);
}

core::Result<pb::DeviceReply> TaskRunner::device_command(const pb::DeviceCommand& cmd) {
  if (devices_ == nullptr) return Error(Errc::unavailable, "this control server has no devices");
  const bool motion = !(cmd.action() == "read" || cmd.action() == "force" || cmd.action().empty());
  if (!motion) return execute_device_command(*devices_, cmd, nullptr);
  {
    std::lock_guard lock(m_);
    if (!lease_.empty()) {
      return Error(
          Errc::busy,
          fmt::format("{} {} refused: hardware is in use by {}", cmd.device(), cmd.action(),
                      lease_ == "manual" ? "another manual command" : "run " + lease_));
    }
    lease_ = "manual";
  }
  auto r = execute_device_command(*devices_, cmd, nullptr);
  {
    std::lock_guard lock(m_);
    if (lease_ == "manual") lease_.clear();
  }
  return r;
}

std::vector<pb::DeviceStatus> TaskRunner::device_status() {
  if (devices_ == nullptr) return {};
  return read_device_status(*devices_);
}

}  // namespace semservo::tasks
