#pragma once
/// The task API of the C++ client: start a task with typed parameters, follow its progress,
/// wait for its result, cancel it, query runs, and send manual device commands.
#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <map>
#include <mutex>
#include <optional>
#include <string>
#include <variant>

#include "semservo/client/client.hpp"
#include "semservo/v1/envelope.pb.h"

namespace semservo::client {

/// A parameter value as typed on a command line or in code.
using TaskParam = std::variant<double, std::int64_t, bool, std::string>;
using TaskParams = std::map<std::string, TaskParam>;

/// Takes over the client's message handler to route task progress and results.
/// Thread safety: every member may be called from any thread; progress callbacks run on the
/// calling thread of wait()/run().
class TaskClient {
 public:
  using ProgressFn = std::function<void(const v1::TaskProgress&)>;

  explicit TaskClient(Client& client);
  ~TaskClient();

  /// Starts a run; errors carry the server's reason (unknown task, bad parameter, busy, role).
  core::Result<v1::TaskStarted> start(const std::string& task, const TaskParams& params = {});
  /// Waits for the result, calling on_progress for each progress event (in order).
  core::Result<v1::TaskResult> wait(const std::string& run_id, std::chrono::milliseconds timeout,
                                    const ProgressFn& on_progress = {});
  /// start() then wait().
  core::Result<v1::TaskResult> run(const std::string& task, const TaskParams& params,
                                   std::chrono::milliseconds timeout,
                                   const ProgressFn& on_progress = {});
  /// Cancels a run (empty: the one holding the hardware lease).
  core::Status cancel(const std::string& run_id = {});
  /// Progress of one or all runs; asking about one run also follows it (see wait()).
  core::Result<v1::TaskStatusReply> status(const std::string& run_id = {});
  /// A manual device command (stage, manipulator, gripper).
  core::Result<v1::DeviceReply> device(const v1::DeviceCommand& cmd);

 private:
  struct RunEvents {
    std::deque<v1::TaskProgress> progress;
    std::optional<v1::TaskResult> result;
  };
  void on_message(const net::Envelope& env);

  Client& client_;
  std::mutex m_;
  std::condition_variable cv_;
  std::map<std::string, RunEvents> runs_;
};

/// Reads a reply that should be `want`; a Status reply becomes its error.
core::Status status_error(const net::Envelope& reply);

}  // namespace semservo::client
