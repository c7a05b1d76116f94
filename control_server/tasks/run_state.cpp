#include "run_state.hpp"

#include "semservo/net/convert.hpp"
#include "semservo/tasks/task.hpp"

namespace semservo::tasks {

namespace pb = semservo::v1;
using core::Errc;
using core::Error;

RunState RunState::finish(core::Status st, const core::Status& write_error,
                          const CancelToken& cancel) {
  // A run whose record could not be written (full disk, no permission) did not succeed, even if
  // the task carried on past the failed write.
  if (!st && write_error) st = write_error;
  if (st && st.code == make_error_code(Errc::cancelled))
    return {pb::TASK_STATE_CANCELLED, std::move(st)};
  if (st) return {pb::TASK_STATE_FAILED, std::move(st)};
  if (cancel.cancelled())
    return {pb::TASK_STATE_CANCELLED, Error(Errc::cancelled, cancel.reason())};
  return {pb::TASK_STATE_SUCCEEDED, {}};
}

pb::Code RunState::code() const {
  if (status_ && status_.code.category() != core::semservo_category()) return pb::INTERNAL;
  return net::to_code(status_.code);
}

std::string RunState::name() const { return net::task_state_name(state_); }

bool RunState::fail_on_write(const core::Status& error) {
  if (!succeeded()) return false;
  state_ = pb::TASK_STATE_FAILED;
  status_ = error;
  return true;
}

}  // namespace semservo::tasks
