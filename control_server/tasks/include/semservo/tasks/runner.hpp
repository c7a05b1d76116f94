#pragma once
/// Runs tasks: start / cancel / status, progress events to every watcher, a final result with
/// status and reason, one run directory per run, and the hardware lease (at most one task that
/// moves hardware at a time; observers are unlimited).
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include "semservo/tasks/lease.hpp"
#include "semservo/tasks/task.hpp"
#include "semservo/v1/device.pb.h"
#include "semservo/v1/envelope.pb.h"
#include "semservo/v1/task.pb.h"

namespace semservo::tasks {

class RunRecorder;

struct RunnerOptions {
  std::filesystem::path runs_dir = "runs";
  /// [tasks.NAME] tables of the config file.
  std::map<std::string, std::map<std::string, ParamValue>> task_defaults;
  std::string software = "semservo-control-server";
  /// The default gate's criteria ([quality] of the config); tasks with a min_snr_db parameter
  /// add theirs.
  QualityCriteria quality;
  QualityGate
      gate;  ///< empty = every frame passes; the control server installs quality_gate(quality)
  /// Finished runs kept in memory for status and wait queries (each holds its parameters,
  /// progress and result, 12-16 KB); older ones are on disk (`semservo runs list`). 64, not 256:
  /// a soak running a task every 5 s grew 7 % in resident memory until 256 were kept.
  std::size_t max_finished_kept = 64;
};

/// Thread safety: every member may be called from any thread. Watchers are called from task
/// threads and must not block (post to your own executor).
class TaskRunner {
 public:
  /// An envelope with task_progress or task_result.
  using Watcher = std::function<void(const semservo::v1::Envelope&)>;

  TaskRunner(const TaskRegistry& registry, FrameSource* frames, DeviceHub* devices,
             RunnerOptions options);
  ~TaskRunner();  ///< cancels every run and joins its thread
  TaskRunner(const TaskRunner&) = delete;
  TaskRunner& operator=(const TaskRunner&) = delete;

  /// Validates and starts a run. Errors: not_found (unknown task), invalid_argument /
  /// out_of_range (parameters), busy (hardware lease held), unavailable (run dir).
  /// `on_created` runs with the new run id before any event of the run is published (so a
  /// caller can start watching it without missing one).
  core::Result<semservo::v1::TaskStarted> start(
      const semservo::v1::TaskRequest& request, const std::string& who = {},
      const std::function<void(const std::string&)>& on_created = {});
  /// Cancels a run; empty run_id = the run holding the hardware lease.
  core::Status cancel(const std::string& run_id, const std::string& who = {});
  /// Progress of one run or of all known runs (running first).
  semservo::v1::TaskStatusReply status(const std::string& run_id = {}) const;
  std::optional<semservo::v1::TaskResult> result(const std::string& run_id) const;
  /// Blocks until the run finishes or the timeout expires.
  std::optional<semservo::v1::TaskResult> wait(const std::string& run_id,
                                               std::chrono::milliseconds timeout);

  int watch(Watcher w);
  void unwatch(int id);

  /// Manual device command (dashboard, `semservo stage move`): reads are always allowed;
  /// motion takes the hardware lease for its duration and is refused (busy) while a task holds it.
  core::Result<semservo::v1::DeviceReply> device_command(const semservo::v1::DeviceCommand& cmd);
  /// Status of every device (for ServerStatus and the dashboard).
  std::vector<semservo::v1::DeviceStatus> device_status();

  /// Run id of the lease holder ("manual" for a manual device command), if any.
  std::optional<std::string> lease_holder() const;
  /// "run ID (task)" of the run holding the SEM's imaging parameters (TaskInfo::holds_imaging),
  /// if any.
  std::optional<std::string> imaging_holder() const;
  const TaskRegistry& registry() const { return registry_; }
  const RunnerOptions& options() const { return options_; }
  void cancel_all(const std::string& reason);

 private:
  struct Run;
  void execute(std::shared_ptr<Run> run, HardwareLease::Guard lease);
  TaskContext::Env context_env(const std::shared_ptr<Run>& run);
  void report(Run& run, const Progress& p);
  static RunRecorder recorder_of(Run& run);
  /// Under m_: the busy error naming who holds the lease.
  core::Error hardware_busy(const HardwareLease::Holder& holder) const;
  /// Under m_: moves out the threads of ended runs and forgets the oldest finished runs.
  void forget_finished(std::vector<std::thread>& to_join);
  void publish(const semservo::v1::Envelope& e);
  std::string make_run_id(const std::string& task);

  const TaskRegistry& registry_;
  FrameSource* frames_;
  DeviceHub* devices_;
  RunnerOptions options_;

  mutable std::mutex m_;
  std::condition_variable done_cv_;
  std::map<std::string, std::shared_ptr<Run>> runs_;
  std::vector<std::string> finished_order_;
  HardwareLease lease_;
  std::mutex watchers_m_;
  std::map<int, Watcher> watchers_;
  int next_watcher_ = 1;
  unsigned run_counter_ = 0;
};

/// Executes one device command on the hub (caller holds the lease for motion). Motion commands
/// check `cancel` between steps so a cancel stops the stage where it is. `rate_v_per_s` > 0
/// limits a stage axis' slew rate (volt moves).
core::Result<semservo::v1::DeviceReply> execute_device_command(
    DeviceHub& hub, const semservo::v1::DeviceCommand& cmd, const CancelToken* cancel,
    const std::function<void(double)>& on_step = {}, double rate_v_per_s = 0);
std::vector<semservo::v1::DeviceStatus> read_device_status(DeviceHub& hub);

}  // namespace semservo::tasks
