#include "semservo/client/tasks.hpp"

#include <fmt/format.h>

#include "semservo/net/convert.hpp"

namespace semservo::client {

using core::Errc;
using core::Error;

core::Status status_error(const net::Envelope& reply) {
  if (reply.body_case() == net::Envelope::kStatus) return net::from_proto(reply.status());
  return {};
}

TaskClient::TaskClient(Client& client) : client_(client) {
  client_.set_message_handler([this](const net::Envelope& e) { on_message(e); });
}

TaskClient::~TaskClient() { client_.set_message_handler({}); }

void TaskClient::on_message(const net::Envelope& e) {
  {
    std::lock_guard l(m_);
    if (e.has_task_progress()) {
      auto& r = runs_[e.task_progress().run_id()];
      if (r.progress.size() < 100000) r.progress.push_back(e.task_progress());
    } else if (e.has_task_result()) {
      runs_[e.task_result().run_id()].result = e.task_result();
    } else {
      return;
    }
  }
  cv_.notify_all();
}

core::Result<v1::TaskStarted> TaskClient::start(const std::string& task, const TaskParams& params) {
  net::Envelope env;
  auto* req = env.mutable_task_request();
  req->set_task(task);
  for (const auto& [k, v] : params) {
    auto& out = (*req->mutable_params())[k];
    std::visit(
        [&](const auto& x) {
          using T = std::decay_t<decltype(x)>;
          if constexpr (std::is_same_v<T, double>)
            out.set_number(x);
          else if constexpr (std::is_same_v<T, std::int64_t>)
            out.set_integer(x);
          else if constexpr (std::is_same_v<T, bool>)
            out.set_flag(x);
          else
            out.set_text(x);
        },
        v);
  }
  auto r = client_.request(std::move(env));
  if (!r) return r.error();
  if (auto st = status_error(*r)) return st;
  if (!r->has_task_started()) {
    return Error(Errc::protocol_error,
                 fmt::format("answered a task request with {}", net::body_name(*r)));
  }
  return r->task_started();
}

core::Result<v1::TaskResult> TaskClient::wait(const std::string& run_id,
                                              std::chrono::milliseconds timeout,
                                              const ProgressFn& on_progress) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  std::unique_lock l(m_);
  while (true) {
    auto& r = runs_[run_id];
    while (!r.progress.empty()) {
      auto p = std::move(r.progress.front());
      r.progress.pop_front();
      if (on_progress) {
        l.unlock();
        on_progress(p);
        l.lock();
      }
    }
    if (r.result) {
      auto res = *r.result;
      runs_.erase(run_id);
      return res;
    }
    if (!client_.connected())
      return Error(Errc::unavailable, "connection to the control server was lost");
    if (cv_.wait_until(l, std::min(deadline, std::chrono::steady_clock::now() +
                                                 std::chrono::milliseconds(200))) ==
            std::cv_status::timeout &&
        std::chrono::steady_clock::now() >= deadline) {
      return Error(Errc::timeout, fmt::format("run {} did not finish within {} s", run_id,
                                              std::chrono::duration<double>(timeout).count()));
    }
  }
}

core::Result<v1::TaskResult> TaskClient::run(const std::string& task, const TaskParams& params,
                                             std::chrono::milliseconds timeout,
                                             const ProgressFn& on_progress) {
  auto s = start(task, params);
  if (!s) return s.error();
  return wait(s->run_id(), timeout, on_progress);
}

core::Status TaskClient::cancel(const std::string& run_id) {
  net::Envelope env;
  env.mutable_cancel_task()->set_run_id(run_id);
  auto r = client_.request(std::move(env));
  if (!r) return r.error();
  return status_error(*r);
}

core::Result<v1::TaskStatusReply> TaskClient::status(const std::string& run_id) {
  net::Envelope env;
  env.mutable_task_status_request()->set_run_id(run_id);
  auto r = client_.request(std::move(env));
  if (!r) return r.error();
  if (auto st = status_error(*r)) return st;
  if (!r->has_task_status_reply()) {
    return Error(Errc::protocol_error,
                 fmt::format("answered a task status request with {}", net::body_name(*r)));
  }
  return r->task_status_reply();
}

core::Result<v1::DeviceReply> TaskClient::device(const v1::DeviceCommand& cmd) {
  net::Envelope env;
  *env.mutable_device_command() = cmd;
  auto r = client_.request(std::move(env), std::chrono::seconds(30));
  if (!r) return r.error();
  if (auto st = status_error(*r)) return st;
  if (!r->has_device_reply()) {
    return Error(Errc::protocol_error,
                 fmt::format("answered a device command with {}", net::body_name(*r)));
  }
  return r->device_reply();
}

}  // namespace semservo::client
