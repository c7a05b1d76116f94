#include "semservo/tasks/runner.hpp"

#include <algorithm>
#include <ctime>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "run_recorder.hpp"
#include "run_state.hpp"
#include "semservo/core/process.hpp"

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
  // The counter before the name: two runs started in the same millisecond still sort by start
  // (run directories are listed newest first by name).
  return fmt::format("{}{:03d}-{:04d}-{}", buf, ms, ++run_counter_ % 10000, task);
}

core::Error TaskRunner::hardware_busy(const HardwareLease::Holder& holder) const {
  auto it = holder.is_manual() ? runs_.end() : runs_.find(holder.run_id);
  return Error(Errc::busy,
               fmt::format("hardware is in use by {}{}; cancel it or wait for it to finish",
                           holder.is_manual() ? "a manual device command" : "run " + holder.run_id,
                           it != runs_.end() ? " (" + it->second->info->name + ")" : ""));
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
  HardwareLease::Guard lease;        // given back by any return before the run's thread takes it
  std::vector<std::thread> to_join;  // moved out under the lock, so each is joined once
  {
    std::lock_guard lock(m_);
    if (info->moves_hardware) {
      if (auto holder = lease_.holder()) return hardware_busy(*holder);
    }
    run->id = make_run_id(info->name);
    run->info = info;
    run->params = std::move(*params);
    run->who = who;
    run->started = std::chrono::system_clock::now();
    auto dir = RunDir::create(options_.runs_dir, run->id);
    if (!dir) return dir.error();
    run->dir = std::move(*dir);
    if (auto st = recorder_of(*run).write_params(who, options_.software)) return st;
    run->progress.set_run_id(run->id);
    run->progress.set_task(info->name);
    run->progress.set_state(pb::TASK_STATE_RUNNING);
    run->progress.set_fraction(-1);
    run->progress.set_message("started");
    // Free: every taker of the lease holds m_ while it checks and takes it.
    if (info->moves_hardware) lease = lease_.acquire(HardwareLease::Holder::run(run->id));
    runs_[run->id] = run;
    forget_finished(to_join);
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
    run->thread = std::thread([this, run, lease = std::move(lease)]() mutable {
      core::name_this_thread("task");
      execute(run, std::move(lease));
    });
  }
  return started;
}

void TaskRunner::forget_finished(std::vector<std::thread>& to_join) {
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

RunRecorder TaskRunner::recorder_of(Run& run) {
  return RunRecorder({run.id, *run.info, run.params, *run.dir, run.started});
}

TaskContext::Env TaskRunner::context_env(const std::shared_ptr<Run>& run) {
  TaskContext::Env env;
  env.run_id = run->id;
  env.info = run->info;
  env.params = run->params;
  env.cancel = &run->token;
  env.frames = frames_;
  env.devices = run->info->moves_hardware || run->info->reads_devices ? devices_ : nullptr;
  env.run_dir = &*run->dir;
  env.gate = options_.gate;
  env.criteria = options_.quality;
  env.report = [this, run](const Progress& p) { report(*run, p); };
  return env;
}

void TaskRunner::report(Run& run, const Progress& p) {
  pb::Envelope e;
  {
    std::lock_guard lock(m_);
    auto& pr = run.progress;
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
}

namespace {

core::Status run_task(const TaskInfo& info, TaskContext& ctx) {
  try {
    auto task = info.make();
    return task->run(ctx);
  } catch (const std::exception& ex) {
    return Error(Errc::internal, fmt::format("task {} failed: {}", info.name, ex.what()));
  }
}

pb::TaskResult make_result(const std::string& run_id, const TaskInfo& info, const TaskContext& ctx,
                           const RunState& outcome, double wall_s, const fs::path& dir) {
  pb::TaskResult result;
  result.set_run_id(run_id);
  result.set_task(info.name);
  result.set_state(outcome.state());
  result.mutable_status()->set_code(outcome.code());
  result.mutable_status()->set_reason(outcome.reason());
  for (const auto& [k, v] : ctx.metrics()) (*result.mutable_metrics())[k] = v;
  for (const auto& [k, v] : ctx.info()) (*result.mutable_info())[k] = v;
  result.set_frames_used(ctx.frames_used());
  result.set_wall_s(wall_s);
  result.set_run_dir(fs::absolute(dir).string());
  return result;
}

}  // namespace

void TaskRunner::execute(std::shared_ptr<Run> run, HardwareLease::Guard lease) {
  TaskContext ctx(context_env(run));
  RunState outcome = RunState::finish(run_task(*run->info, ctx), ctx.write_error(), run->token);
  RunRecorder recorder = recorder_of(*run);
  recorder.record(ctx, outcome);
  const double wall_s = recorder.wall_s();
  pb::TaskResult result = make_result(run->id, *run->info, ctx, outcome, wall_s, run->dir->path());

  pb::Envelope e;
  {
    std::lock_guard lock(m_);
    run->progress.set_state(outcome.state());
    if (outcome.succeeded()) run->progress.set_fraction(1.0);
    run->progress.set_message(outcome.status() ? outcome.status().message() : "done");
    run->result = result;
    lease.release();
    finished_order_.push_back(run->id);
    *e.mutable_task_result() = std::move(result);
  }
  spdlog::info("task {} run {} {}: {} ({} frames, {:.2f} s)", run->info->name, run->id,
               outcome.name(), outcome.reason(), ctx.frames_used(), wall_s);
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
      auto holder = lease_.holder();
      if (!holder || holder->is_manual()) {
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
        id = holder->run_id;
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
  auto holder = lease_.holder();
  if (!holder) return std::nullopt;
  return holder->id();
}

std::optional<std::string> TaskRunner::imaging_holder() const {
  std::lock_guard lock(m_);
  auto holder = lease_.holder();
  if (!holder || holder->is_manual()) return std::nullopt;
  auto it = runs_.find(holder->run_id);
  if (it == runs_.end() || !it->second->info->holds_imaging) return std::nullopt;
  return fmt::format("run {} ({})", it->first, it->second->info->name);
}

core::Result<pb::DeviceReply> TaskRunner::device_command(const pb::DeviceCommand& cmd) {
  if (devices_ == nullptr) return Error(Errc::unavailable, "this control server has no devices");
  const bool motion = !(cmd.action() == "read" || cmd.action() == "force" || cmd.action().empty());
  if (!motion) return execute_device_command(*devices_, cmd, nullptr);
  HardwareLease::Guard lease;  // held for the command, given back however it ends
  {
    std::lock_guard lock(m_);
    if (auto holder = lease_.holder()) {
      return Error(
          Errc::busy,
          fmt::format("{} {} refused: hardware is in use by {}", cmd.device(), cmd.action(),
                      holder->is_manual() ? "another manual command" : "run " + holder->run_id));
    }
    lease = lease_.acquire(HardwareLease::Holder::manual());
  }
  return execute_device_command(*devices_, cmd, nullptr);
}

std::vector<pb::DeviceStatus> TaskRunner::device_status() {
  if (devices_ == nullptr) return {};
  return read_device_status(*devices_);
}

}  // namespace semservo::tasks
