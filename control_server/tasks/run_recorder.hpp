#pragma once
// Writes a run's directory (private to the runner): params.json when it starts; iterations.csv,
// plots/ and summary.json when it ends.
#include <chrono>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "run_state.hpp"
#include "semservo/tasks/task.hpp"

namespace semservo::tasks {

/// The facts of one run that its record names.
struct RecordedRun {
  const std::string& id;
  const TaskInfo& info;
  const Params& params;
  RunDir& dir;
  std::chrono::system_clock::time_point started;
};

/// Thread safety: one recorder per run, used from one thread at a time.
class RunRecorder {
 public:
  explicit RunRecorder(RecordedRun run) : run_(run) {}

  /// params.json: the task, its resolved parameters, who asked and when.
  core::Status write_params(const std::string& requested_by, const std::string& software) const;

  /// The record of the ended run: iterations.csv (when the task logged metrics), its plots (the
  /// task's PlotRequests, else one per metric, at most 8), then summary.json. A failed write
  /// fails a run that would otherwise have succeeded (`outcome`); after a failure or a cancel it
  /// is added to the summary's notes.
  void record(const TaskContext& ctx, RunState& outcome);
  /// The run's wall time, taken when the plots were done (summary.json and the result agree).
  double wall_s() const { return wall_s_; }

 private:
  void write_iterations(const TaskContext& ctx);
  void write_plots(const TaskContext& ctx);
  void write_summary(const TaskContext& ctx);
  std::vector<PlotRequest> plot_requests(const TaskContext& ctx) const;
  nlohmann::json summary(const TaskContext& ctx) const;
  void write_failed(const core::Status& error);

  RecordedRun run_;
  RunState* outcome_ = nullptr;
  std::vector<std::string> notes_, plots_;
  double wall_s_ = 0;
};

}  // namespace semservo::tasks
