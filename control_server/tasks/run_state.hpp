#pragma once
// A run's state machine (private to the runner). A run starts running and makes one transition
// to a final state, decided by what its task returned and whether it was cancelled; a failed
// write of its run directory afterwards turns a success into a failure.
#include <string>

#include "semservo/core/error.hpp"
#include "semservo/v1/task.pb.h"

namespace semservo::tasks {

class CancelToken;

class RunState {
 public:
  /// The final state of a run whose task returned `task_status`: cancelled for Errc::cancelled,
  /// failed for any other error; for ok, failed when one of the task's run-directory writes
  /// failed (`write_error`), cancelled when a cancel came (the task finished anyway), else
  /// succeeded.
  static RunState finish(core::Status task_status, const core::Status& write_error,
                         const CancelToken& cancel);

  semservo::v1::TaskState state() const { return state_; }
  bool succeeded() const { return state_ == semservo::v1::TASK_STATE_SUCCEEDED; }
  const core::Status& status() const { return status_; }
  /// The status' protocol code (an error outside the semservo category is internal).
  semservo::v1::Code code() const;
  /// "succeeded", "failed", "cancelled" (summary.json and the log).
  std::string name() const;
  /// The status' message, "ok" on success.
  std::string reason() const { return status_ ? status_.message() : "ok"; }

  /// A run-directory write failed after the task ended: a run that would have succeeded fails
  /// with it (returns true); after a failure or a cancel the state stays (returns false, the
  /// caller notes it).
  bool fail_on_write(const core::Status& error);

 private:
  RunState(semservo::v1::TaskState state, core::Status status)
      : state_(state), status_(std::move(status)) {}
  semservo::v1::TaskState state_;
  core::Status status_;
};

}  // namespace semservo::tasks
