#include "semservo/tasks/task.hpp"

#include <algorithm>

#include <fmt/format.h>

namespace semservo::tasks {

using core::Errc;
using core::Error;

void CancelToken::cancel(std::string reason) {
  {
    std::lock_guard lock(m_);
    if (reason_set_) return;
    reason_set_ = true;
    reason_ = std::move(reason);
  }
  // Runs the on_cancel callbacks here and wakes every wait on token().
  source_.request_stop();
}

std::string CancelToken::reason() const {
  std::lock_guard lock(m_);
  return reason_;
}

bool CancelToken::sleep_for(std::chrono::nanoseconds d) const {
  std::mutex m;
  std::condition_variable_any cv;
  std::unique_lock lock(m);
  auto stop = token();
  cv.wait_for(lock, stop, d, [&] { return stop.stop_requested(); });
  return stop.stop_requested();  // not the wait's value: it may be false for a stop that just came
}

void CancelToken::on_cancel(std::function<void()> fn) {
  // A stop_callback constructed after the stop request runs at once, in this thread.
  auto cb = std::make_unique<std::stop_callback<std::function<void()>>>(token(), std::move(fn));
  std::lock_guard lock(m_);
  callbacks_.push_back(std::move(cb));
}

core::Status TaskRegistry::add(TaskInfo info) {
  if (info.name.empty() || !info.make) {
    return Error(Errc::invalid_argument, "a task needs a name and a factory");
  }
  if (find(info.name) != nullptr) {
    return Error(Errc::invalid_argument, fmt::format("task '{}' is already registered", info.name));
  }
  if (info.holds_imaging && !info.moves_hardware) {
    return Error(Errc::invalid_argument,
                 fmt::format("task '{}' holds the imaging parameters without the hardware lease",
                             info.name));
  }
  for (std::size_t i = 0; i < info.params.size(); ++i) {
    for (std::size_t j = i + 1; j < info.params.size(); ++j) {
      if (info.params[i].name == info.params[j].name) {
        return Error(Errc::invalid_argument, fmt::format("task '{}' declares parameter '{}' twice",
                                                         info.name, info.params[i].name));
      }
    }
  }
  // The declared defaults must themselves be valid.
  if (auto r = resolve_params(info.name, info.params, {}); !r) return r.error();
  tasks_.push_back(std::make_unique<TaskInfo>(std::move(info)));
  return {};
}

const TaskInfo* TaskRegistry::find(std::string_view name) const {
  for (const auto& t : tasks_) {
    if (t->name == name) return t.get();
  }
  return nullptr;
}

std::vector<const TaskInfo*> TaskRegistry::list() const {
  std::vector<const TaskInfo*> out;
  for (const auto& t : tasks_) out.push_back(t.get());
  std::sort(out.begin(), out.end(), [](auto* a, auto* b) { return a->name < b->name; });
  return out;
}

nlohmann::json TaskRegistry::describe() const {
  nlohmann::json out = nlohmann::json::array();
  for (const auto* t : list()) {
    nlohmann::json params = nlohmann::json::array();
    for (const auto& p : t->params) {
      nlohmann::json j = {{"name", p.name},
                          {"type", type_name(p.type)},
                          {"default", to_json(p.default_value)},
                          {"unit", p.unit},
                          {"description", p.description}};
      if (p.type == ParamType::number || p.type == ParamType::integer) {
        if (std::isfinite(p.min)) j["min"] = p.min;
        if (std::isfinite(p.max)) j["max"] = p.max;
      }
      if (!p.choices.empty()) j["choices"] = p.choices;
      params.push_back(std::move(j));
    }
    out.push_back({{"name", t->name},
                   {"description", t->description},
                   {"moves_hardware", t->moves_hardware},
                   {"holds_imaging", t->holds_imaging},
                   {"params", std::move(params)}});
  }
  return out;
}

TaskContext::TaskContext(Env env)
    : env_(std::move(env)), t0_(std::chrono::steady_clock::now()), fresh_(env_.frames) {}

core::Status TaskContext::check() const {
  if (cancelled()) return Error(Errc::cancelled, env_.cancel->reason());
  return {};
}

FrameSource& TaskContext::frames() {
  if (env_.frames == nullptr) throw std::logic_error("no image link in this control server");
  return *env_.frames;
}

DeviceHub& TaskContext::devices() {
  if (env_.devices == nullptr) {
    throw std::logic_error(
        fmt::format("task {} does not hold the hardware lease", env_.info->name));
  }
  return *env_.devices;
}

core::Result<core::FramePtr> TaskContext::next_frame(std::chrono::milliseconds timeout) {
  if (env_.frames == nullptr)
    return Error(Errc::unavailable, "no image link: the control server has no image server");
  auto r = fresh_.next(
      timeout, [this] { return check(); }, env_.cancel->token());
  if (r.ok()) ++frames_used_;
  return r;
}

core::Result<ParamChange> TaskContext::set_param(const std::string& name, double value) {
  auto r = frames().set_param(name, value);
  if (r.ok()) fresh_.mark_param(*r);
  return r;
}

core::Status TaskContext::save_frame(const std::string& name, const core::Frame& frame,
                                     const nlohmann::json& extra) {
  auto r = env_.run_dir->save_frame(name, frame, extra);
  if (!r) {
    core::Status st = r.error();
    note_write_error(st);
    return st;
  }
  return {};
}

QualityVerdict TaskContext::quality(const core::Frame& frame) const {
  if (!env_.gate) return {true, 0, 0, {}};
  return env_.gate(frame);
}

void TaskContext::progress(const Progress& p) {
  if (!p.metrics.empty()) log_.add(p.iteration, p.frame_sequence, elapsed_s(), p.metrics);
  if (env_.report) env_.report(p);
}

void TaskContext::message(const std::string& text) {
  Progress p;
  p.message = text;
  if (env_.report) env_.report(p);
}

double TaskContext::elapsed_s() const {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
}

}  // namespace semservo::tasks
