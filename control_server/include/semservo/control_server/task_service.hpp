#pragma once
/// The seam for the task runner: the control server hands every task-related envelope
/// (TaskRequest, CancelTask, TaskStatusRequest, DeviceCommand) to a TaskService together with
/// a channel back to the client that sent it. The service answers through the channel (echoing
/// the request_id) and may keep pushing TaskProgress / TaskResult on it while the task runs.
/// Whoever builds the ControlServer chooses the implementation (ControlServer's `make_tasks`;
/// the daemon's is tasks::make_task_service, in semservo::task_service).
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "semservo/net/session.hpp"

namespace semservo::control_server {

class ImageLink;
struct ControlServerOptions;

/// A client session as seen by a task: sends are dropped once the client has gone.
/// Thread safety: send() and open() from any thread.
class ClientChannel {
 public:
  explicit ClientChannel(std::weak_ptr<net::Session> s) : session_(std::move(s)) {}
  void send(const net::Envelope& env) const {
    if (auto s = session_.lock()) s->send(env);
  }
  bool open() const {
    auto s = session_.lock();
    return s && !s->closed();
  }
  /// Role the client authenticated as (semservo.v1.Role); ROLE_ADMIN without authentication.
  int role() const {
    auto s = session_.lock();
    return s ? s->role : 0;
  }

 private:
  std::weak_ptr<net::Session> session_;
};

/// Thread safety: handle() is called on the network thread and must not block; run long work on
/// the service's own threads. snapshot() may be called from any thread.
class TaskService {
 public:
  virtual ~TaskService() = default;
  /// One task-related envelope from a client.
  virtual void handle(const net::Envelope& env, std::shared_ptr<ClientChannel> client) = 0;
  /// Known runs, for ServerStatus.tasks.
  virtual std::vector<v1::TaskProgress> snapshot() const { return {}; }
  /// The run holding the SEM's imaging parameters ("run ID (task)"), if any: while it runs the
  /// control server refuses clients' parameter changes.
  virtual std::optional<std::string> imaging_holder() const { return std::nullopt; }
  /// Called once at shutdown before the network stops (cancel runs, release devices).
  virtual void stop() {}
};

/// Answers every task envelope with UNIMPLEMENTED and a reason.
class UnimplementedTaskService final : public TaskService {
 public:
  void handle(const net::Envelope& env, std::shared_ptr<ClientChannel> client) override;
};

}  // namespace semservo::control_server
