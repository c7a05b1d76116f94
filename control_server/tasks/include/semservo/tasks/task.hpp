#pragma once
/// The task API: a Task runs with a TaskContext that gives it its parameters, progress
/// reporting, a cancellation token, frames from the image server, the devices (only for tasks
/// holding the hardware lease), its run directory and the image-quality gate.
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <stop_token>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/tasks/fresh_frame_gate.hpp"
#include "semservo/tasks/params.hpp"
#include "semservo/tasks/plot.hpp"
#include "semservo/tasks/run_dir.hpp"

namespace semservo::hw {
class PiezoStage;
class Manipulator;
class Gripper;
}  // namespace semservo::hw

namespace semservo::tasks {

/// Set once by whoever cancels, on a std::stop_source: tasks ask cancelled(), sleep on it, or
/// pass token() to a wait that wakes on cancellation. Callbacks registered with on_cancel run in
/// the cancelling thread (e.g. to stop a motion in progress).
/// Thread safety: all members are safe to call concurrently.
class CancelToken {
 public:
  CancelToken() = default;
  CancelToken(const CancelToken&) = delete;
  CancelToken& operator=(const CancelToken&) = delete;

  void cancel(std::string reason = "cancelled by user");
  bool cancelled() const { return source_.stop_requested(); }
  std::string reason() const;
  /// Sleeps up to `d`; returns true if cancelled (at once when cancelled during the sleep).
  bool sleep_for(std::chrono::nanoseconds d) const;
  /// Registers a callback; runs it at once if already cancelled.
  void on_cancel(std::function<void()> fn);
  /// Requested once cancel() has set the reason.
  std::stop_token token() const { return source_.get_token(); }

 private:
  std::stop_source source_;
  mutable std::mutex m_;
  bool reason_set_ = false;
  std::string reason_;
  std::vector<std::unique_ptr<std::stop_callback<std::function<void()>>>> callbacks_;
};

/// A SEM parameter change as the image server confirmed it.
struct ParamChange {
  double value = 0;
  std::uint64_t effective_from_sequence = 0;  ///< first frame scanned with the new value
  std::uint64_t settings_generation = 0;
};

/// What tasks see of the image server (the control server's image link implements it).
/// Thread safety: implementations must allow calls from several task threads.
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  /// Most recent frame, nullptr before the first.
  virtual core::FramePtr latest() = 0;
  /// Waits for a frame with sequence > after_sequence and settings_generation >= min_generation;
  /// timeout on expiry, unavailable when the image server is gone, cancelled as soon as `stop`
  /// is requested (a task passes its CancelToken::token(), so a cancel ends the wait at once).
  virtual core::Result<core::FramePtr> wait_frame(std::uint64_t after_sequence,
                                                  std::uint64_t min_generation,
                                                  std::chrono::milliseconds timeout,
                                                  std::stop_token stop = {}) = 0;
  virtual core::Result<double> get_param(const std::string& name) = 0;
  /// The number of the next frame to start its scan, asked of the image server now: every frame
  /// from it on is scanned after this call. 0 when the source cannot tell (then only what it has
  /// received bounds what is in flight).
  virtual std::uint64_t next_scan_sequence() { return 0; }
  virtual core::Result<ParamChange> set_param(const std::string& name, double value) = 0;
};

/// The control server's devices, any of which may be absent. The drivers are single-owner, so
/// every use goes through lock(). Thread safety: lock() before touching a device.
class DeviceHub {
 public:
  DeviceHub() = default;
  DeviceHub(hw::PiezoStage* stage, hw::Manipulator* manipulator, hw::Gripper* gripper)
      : stage_(stage), manipulator_(manipulator), gripper_(gripper) {}
  std::unique_lock<std::mutex> lock() { return std::unique_lock(m_); }
  hw::PiezoStage* stage() const { return stage_; }
  hw::Manipulator* manipulator() const { return manipulator_; }
  hw::Gripper* gripper() const { return gripper_; }

 private:
  std::mutex m_;
  hw::PiezoStage* stage_ = nullptr;
  hw::Manipulator* manipulator_ = nullptr;
  hw::Gripper* gripper_ = nullptr;
};

/// Outcome of a quality check on one frame.
struct QualityVerdict {
  bool passed = false;
  double snr_db = 0;            ///< estimated SNR (vision::estimate_snr), reported for information
  double threshold_db = 0;      ///< the SNR floor applied; -inf when the gate has none
  double structure_sigma = 0;   ///< neighbour-line correlation in noise standard deviations
  double line_correlation = 0;  ///< the correlation itself (vision::estimate_structure)
  std::string reason;           ///< why it failed, empty when passed
  double jitter_px = 0;         ///< RMS scan-line jitter the SNR estimate saw (px)
};

/// Decides whether a frame is good enough to act on. The default (quality_gate()) asks whether
/// the frame holds structure at all.
using QualityGate = std::function<QualityVerdict(const core::Frame&)>;

/// What the default gate asks of a frame.
struct QualityCriteria {
  /// Structure: the correlation of neighbouring scan lines must stand this many standard
  /// deviations above 0, the spread a frame of noise alone shows (vision::estimate_structure).
  /// Judged against the frame's own noise floor, so it does not depend on the specimen's
  /// contrast or the dwell: a noise-only frame reads about +-1, the default operating point of
  /// the simulated SEM (512 x 512, 360 ns, in focus) about 360, a 128 x 128 search frame at
  /// -10 dB still about 10.
  double min_structure_sigma = 5;
  /// An absolute floor on the estimated SNR, in dB, for a site or a task that wants one; the
  /// default (-inf) applies none. One dB figure cannot tell a usable frame from noise: at the
  /// default operating point a frame one focus step from best reads 2 dB, and a noise-only
  /// frame reads -20 to -40 dB.
  double min_snr_db = -std::numeric_limits<double>::infinity();
  /// A ceiling on the RMS scan-line jitter (vision::SnrEstimate::jitter_px), in px: line starts
  /// scattered along x blur and shift what registration sees. The default (+inf) applies none.
  double max_jitter_px = std::numeric_limits<double>::infinity();
};

/// One progress report. Metrics become a row of iterations.csv and a point on the live charts.
struct Progress {
  std::uint32_t iteration = 0;
  std::uint64_t frame_sequence = 0;
  std::map<std::string, double> metrics;
  std::string message;
  double fraction = -1;  ///< 0..1 where known
};

/// A curve to draw into plots/<file>.png at the end of the run from the iteration metrics.
struct PlotRequest {
  std::string file;  ///< without extension
  std::string title;
  std::string x;  ///< metric name, or "iteration" / "frame" / "t_s"
  std::vector<std::string> y;
  std::string x_label, y_label;
  std::vector<double> h_lines;
};

class TaskContext;

/// What every task implements. run() returns ok for success, Errc::cancelled when it stopped on
/// cancel, and any other error with a reason for failure. It may throw; the runner turns that
/// into a failed result.
class Task {
 public:
  virtual ~Task() = default;
  virtual core::Status run(TaskContext& ctx) = 0;
};

/// How a task is registered.
struct TaskInfo {
  std::string name;             ///< e.g. "autofocus"
  std::string description;      ///< one line
  bool moves_hardware = false;  ///< needs the hardware lease (stage, manipulator, gripper, focus)
  bool reads_devices = false;   ///< gets the devices without the lease, to read them only
  std::vector<ParamSpec> params;
  std::function<std::unique_ptr<Task>()> make;
  /// Its result depends on the image staying as the task set it up (a focus curve, a servo
  /// error): while it runs, clients may not set SEM parameters (they get busy, naming the run).
  /// Needs moves_hardware.
  bool holds_imaging = false;
};

/// Thread safety: fill it before the runner starts; afterwards read-only.
class TaskRegistry {
 public:
  core::Status add(TaskInfo info);
  const TaskInfo* find(std::string_view name) const;
  std::vector<const TaskInfo*> list() const;
  nlohmann::json describe() const;  ///< names, descriptions and parameter specs

 private:
  std::vector<std::unique_ptr<TaskInfo>> tasks_;
};

/// A task's view of the world. Used only from the task's own thread.
class TaskContext {
 public:
  struct Env {
    std::string run_id;
    const TaskInfo* info = nullptr;
    Params params;
    CancelToken* cancel = nullptr;
    FrameSource* frames = nullptr;
    DeviceHub* devices = nullptr;  ///< null unless the task holds the hardware lease
    RunDir* run_dir = nullptr;
    QualityGate gate;
    QualityCriteria criteria;  ///< what `gate` was built from (the site's [quality] table)
    std::function<void(const Progress&)> report;
  };
  explicit TaskContext(Env env);

  const std::string& run_id() const { return env_.run_id; }
  const Params& params() const { return env_.params; }
  CancelToken& cancel() { return *env_.cancel; }
  bool cancelled() const { return env_.cancel->cancelled(); }
  /// ok, or Errc::cancelled with the cancel reason: `if (auto st = ctx.check()) return st;`.
  core::Status check() const;

  bool has_frames() const { return env_.frames != nullptr; }
  FrameSource& frames();
  /// Next frame newer than the last one this task saw and scanned after its last set_param took
  /// effect (so a control loop never acts on a stale frame). Counts towards frames_used.
  core::Result<core::FramePtr> next_frame(
      std::chrono::milliseconds timeout = std::chrono::seconds(5));
  /// Sets a SEM parameter; the next next_frame() waits for a frame that uses it.
  core::Result<ParamChange> set_param(const std::string& name, double value);

  /// Devices; unavailable for tasks registered without moves_hardware.
  bool has_devices() const { return env_.devices != nullptr; }
  DeviceHub& devices();

  RunDir& run_dir() { return *env_.run_dir; }
  /// Saves a frame as TIFF in the run directory (the "chosen frames"). A failed write is
  /// returned and also remembered: the run then ends Failed with that reason even if the task
  /// carries on (a run whose record is incomplete must not pass as a success).
  core::Status save_frame(const std::string& name, const core::Frame& frame,
                          const nlohmann::json& extra = {});
  /// Remembers a failed run-directory write made by the task itself (the first one wins).
  void note_write_error(const core::Status& st) {
    if (st && !write_error_) write_error_ = st;
  }
  /// The first run-directory write that failed, or ok.
  const core::Status& write_error() const { return write_error_; }

  QualityVerdict quality(const core::Frame& frame) const;
  /// The criteria of the site's gate, for a task that adds its own SNR floor (snr_gate).
  const QualityCriteria& quality_criteria() const { return env_.criteria; }

  /// Reports progress to every watcher and logs the metrics as one CSV row.
  void progress(const Progress& p);
  void message(const std::string& text);
  /// Result metrics and info (end up in the TaskResult and summary.json).
  void result_metric(const std::string& name, double value) { metrics_[name] = value; }
  void result_info(const std::string& name, std::string value) { info_[name] = std::move(value); }
  /// Declares a plot drawn from the iteration metrics when the run ends.
  void plot(PlotRequest p) { plots_.push_back(std::move(p)); }

  std::uint32_t frames_used() const { return frames_used_; }
  /// Counts a frame the task acted on that it obtained without next_frame() (e.g. the servo
  /// rig's own freshness rules).
  void count_frame_used() { ++frames_used_; }
  double elapsed_s() const;

  // Read by the runner after run() returns.
  const std::map<std::string, double>& metrics() const { return metrics_; }
  const std::map<std::string, std::string>& info() const { return info_; }
  const std::vector<PlotRequest>& plots() const { return plots_; }
  const IterationLog& log() const { return log_; }

 private:
  Env env_;
  std::chrono::steady_clock::time_point t0_;
  FreshFrameGate fresh_;  ///< next_frame's: after the last frame seen and the last set_param
  std::uint32_t frames_used_ = 0;
  std::map<std::string, double> metrics_;
  std::map<std::string, std::string> info_;
  std::vector<PlotRequest> plots_;
  IterationLog log_;
  core::Status write_error_;
};

/// The default gate: passes a frame that holds structure (and reaches the SNR floor and stays
/// within the jitter ceiling, if set). Throws std::invalid_argument for a max_jitter_px that is
/// NaN or negative.
QualityGate quality_gate(QualityCriteria criteria = {});
/// The site's criteria (`site`: the [quality] table, e.g. its jitter ceiling) with the SNR floor
/// of a task's own min_snr_db parameter in place of the site's.
QualityGate snr_gate(double min_snr_db, QualityCriteria site = {});

}  // namespace semservo::tasks
