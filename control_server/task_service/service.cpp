#include "semservo/tasks/service.hpp"

#include <condition_variable>
#include <deque>
#include <set>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "semservo/auth/permissions.hpp"
#include "semservo/hw/fake_daq.hpp"
#include "semservo/hw/ftg32_daq_gripper.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"
#include "semservo/hw/plants.hpp"
#include "semservo/hw/serial_daq.hpp"
#include "semservo/hw/serial_line.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/tasks/builtin.hpp"

namespace semservo::tasks {

namespace pb = semservo::v1;
using control_server::ClientChannel;
using core::Errc;
using core::Error;

core::Result<core::FramePtr> ImageLinkFrameSource::wait_frame(std::uint64_t after,
                                                              std::uint64_t min_gen,
                                                              std::chrono::milliseconds timeout,
                                                              std::stop_token stop) {
  return link_.wait_for_frame(after, min_gen, timeout, std::move(stop));
}

core::Result<double> ImageLinkFrameSource::get_param(const std::string& name) {
  auto r = link_.get_param(name);
  if (!r) return r.error();
  if (r->params_size() == 0)
    return Error(Errc::not_found, fmt::format("no SEM parameter '{}'", name));
  return net::numeric_value(r->params(0).value(), name);
}

std::uint64_t ImageLinkFrameSource::next_scan_sequence() {
  // Any parameter will do: the reply carries the image server's next frame number.
  auto r = link_.get_param("dwell_ns");
  return r ? r->next_sequence() : 0;
}

core::Result<ParamChange> ImageLinkFrameSource::set_param(const std::string& name, double value) {
  auto r = link_.set_param(name, value);
  if (!r) return r.error();
  ParamChange c;
  auto v = net::numeric_value(r->param().value(), name);
  c.value = v ? *v : value;
  c.effective_from_sequence = r->effective_from_sequence();
  c.settings_generation = r->settings_generation();
  return c;
}

namespace {

std::vector<TaskRegistration>& registrations() {
  static std::vector<TaskRegistration> r;
  return r;
}

/// Every built-in task (builtin.hpp), then those of the modules that added theirs; the first
/// registration that fails ends it.
core::Status register_all_tasks(TaskRegistry& registry, ServoSession& servo) {
  constexpr TaskRegistration builtin[] = {register_device_tasks, register_quality_tasks,
                                          register_focus_tasks,  register_stigmation_tasks,
                                          register_drift_tasks,  register_handling_tasks};
  for (auto fn : builtin) {
    if (auto st = fn(registry)) return st;
  }
  if (auto st = register_servo_tasks(registry, servo)) return st;
  for (auto fn : registrations()) {
    if (auto st = fn(registry)) return st;
  }
  return {};
}

/// Runs blocking work (device commands) off the network thread, in order.
class Worker {
 public:
  Worker() : t_([this] { loop(); }) {}
  ~Worker() {
    {
      std::lock_guard l(m_);
      stop_ = true;
    }
    cv_.notify_all();
    t_.join();
  }
  void post(std::function<void()> f) {
    {
      std::lock_guard l(m_);
      q_.push_back(std::move(f));
    }
    cv_.notify_one();
  }

 private:
  void loop() {
    while (true) {
      std::function<void()> f;
      {
        std::unique_lock l(m_);
        cv_.wait(l, [&] { return stop_ || !q_.empty(); });
        if (q_.empty()) return;
        f = std::move(q_.front());
        q_.pop_front();
      }
      f();
    }
  }
  std::mutex m_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> q_;
  bool stop_ = false;
  std::thread t_;
};

struct Devices {
  std::unique_ptr<hw::PiezoStage> stage;
  std::unique_ptr<hw::Manipulator> manipulator;
  std::unique_ptr<hw::Gripper> gripper;
};

core::Status open_device(hw::Device& d) {
  if (auto st = d.connect()) return st;
  return d.enable();
}

core::Result<Devices> open_devices(const config::Config::Devices& cfg) {
  Devices d;
  if (cfg.stage == "nv40") {
    const auto nv = nv40_config(cfg);
    spdlog::info(
        "stage on {}: installation limits x [{}, {}] V, y [{}, {}] V, z [{}, {}] V (steps of at "
        "most {}, "
        "{}, {} V; the NV 40/3's range is [{}, {}] V)",
        cfg.stage_port, nv.limits[0].min_v, nv.limits[0].max_v, nv.limits[1].min_v,
        nv.limits[1].max_v, nv.limits[2].min_v, nv.limits[2].max_v, nv.limits[0].max_step_v,
        nv.limits[1].max_step_v, nv.limits[2].max_step_v, nv.hardware.min_v, nv.hardware.max_v);
    d.stage = std::make_unique<hw::Nv40SerialStage>(hw::make_asio_serial_line(cfg.stage_port), nv);
    if (auto st = open_device(*d.stage)) {
      return Error(st.code, fmt::format("stage on {}: {}", cfg.stage_port, st.message()));
    }
  }
  if (cfg.manipulator == "mm3a") {
    d.manipulator = std::make_unique<hw::Mm3aSerialManipulator>(
        hw::make_asio_serial_line(cfg.manipulator_port));
    if (auto st = open_device(*d.manipulator)) {
      return Error(st.code,
                   fmt::format("manipulator on {}: {}", cfg.manipulator_port, st.message()));
    }
  }
  if (cfg.gripper == "fake") {
    auto daq = std::make_shared<hw::FakeDaq>(std::make_shared<hw::InMemoryGripperPlant>());
    d.gripper = std::make_unique<hw::FtG32DaqGripper>(daq);
    if (auto st = open_device(*d.gripper))
      return Error(st.code, fmt::format("gripper: {}", st.message()));
  }
  if (cfg.gripper == "serial-daq") {
    hw::SerialConfig line;
    line.baud = 115200;
    line.flow = hw::FlowControl::none;
    auto daq = std::make_shared<hw::SerialDaq>(hw::make_asio_serial_line(cfg.gripper_port, line));
    d.gripper = std::make_unique<hw::FtG32DaqGripper>(daq);
    if (auto st = open_device(*d.gripper))
      return Error(st.code, fmt::format("gripper on {}: {}", cfg.gripper_port, st.message()));
  }
  return d;
}

class RunnerTaskService final : public control_server::TaskService {
 public:
  RunnerTaskService(control_server::ImageLink& link, config::Config cfg, Devices devices)
      : cfg_(std::move(cfg)),
        devices_(std::move(devices)),
        frames_(link),
        hub_(devices_.stage.get(), devices_.manipulator.get(), devices_.gripper.get()) {
    RunnerOptions o;
    o.runs_dir = cfg_.runs.dir;
    o.software = "semservo-control-server";
    for (const auto& [task, params] : cfg_.task_defaults) {
      for (const auto& [k, v] : params) {
        o.task_defaults[task][k] = std::visit([](const auto& x) { return ParamValue(x); }, v);
      }
    }
    o.quality.min_structure_sigma = cfg_.quality.min_structure_sigma;
    o.quality.min_snr_db = cfg_.quality.min_snr_db;
    o.quality.max_jitter_px = cfg_.quality.max_jitter_px;
    o.gate = quality_gate(o.quality);
    runner_ = std::make_unique<TaskRunner>(registry_, &frames_, &hub_, o);
    watcher_ = runner_->watch([this](const pb::Envelope& e) { on_event(e); });
  }

  core::Status init() { return register_all_tasks(registry_, servo_session_); }

  ~RunnerTaskService() override { stop(); }

  void handle(const net::Envelope& env, std::shared_ptr<ClientChannel> client) override {
    const auto id = env.request_id();
    const auto role = auth::from_proto(static_cast<pb::Role>(client->role()));
    if (auto st = auth::authorize(role, env)) {
      spdlog::warn("refused {}: {}", auth::request_kind(env), st.message());
      client->send(net::make_status(st, id));
      return;
    }
    const std::string who = fmt::format("{} client", auth::role_name(role));
    switch (env.body_case()) {
      case net::Envelope::kTaskRequest: {
        // Watch from creation on so no event of the run is missed; the events may reach the
        // client before the TaskStarted reply (clients buffer them by run id).
        auto r = runner_->start(env.task_request(), who,
                                [&](const std::string& run_id) { add_watcher(run_id, client); });
        if (!r) {
          client->send(net::make_status(r.error(), id));
          return;
        }
        net::Envelope reply;
        reply.set_request_id(id);
        *reply.mutable_task_started() = *r;
        client->send(reply);
        return;
      }
      case net::Envelope::kCancelTask: {
        auto st = runner_->cancel(env.cancel_task().run_id(), who);
        client->send(st ? net::make_status(st, id)
                        : net::make_status(pb::OK, "cancel requested", id));
        return;
      }
      case net::Envelope::kTaskStatusRequest: {
        const auto& run_id = env.task_status_request().run_id();
        net::Envelope reply;
        reply.set_request_id(id);
        *reply.mutable_task_status_reply() = runner_->status(run_id);
        if (!run_id.empty() && reply.task_status_reply().runs_size() == 0) {
          client->send(net::make_status(pb::NOT_FOUND, fmt::format("no run '{}'", run_id), id));
          return;
        }
        // Asking about one run makes this client a watcher of it; a finished run's result is
        // sent at once so a late watcher still learns how it ended.
        if (!run_id.empty()) {
          add_watcher(run_id, client);
          client->send(reply);
          if (auto res = runner_->result(run_id)) {
            net::Envelope e;
            *e.mutable_task_result() = *res;
            client->send(e);
          }
          return;
        }
        client->send(reply);
        return;
      }
      case net::Envelope::kDeviceCommand: {
        worker_.post([this, env, client] {
          auto r = runner_->device_command(env.device_command());
          if (!r) {
            client->send(net::make_status(r.error(), env.request_id()));
            return;
          }
          net::Envelope reply;
          reply.set_request_id(env.request_id());
          *reply.mutable_device_reply() = *r;
          client->send(reply);
        });
        return;
      }
      default:
        client->send(net::make_status(
            pb::UNIMPLEMENTED,
            fmt::format("the task service does not handle {}", net::body_name(env)), id));
    }
  }

  std::vector<pb::TaskProgress> snapshot() const override {
    auto s = runner_->status();
    return {s.runs().begin(), s.runs().end()};
  }

  std::optional<std::string> imaging_holder() const override { return runner_->imaging_holder(); }

  void stop() override {
    if (stopped_.exchange(true)) return;
    runner_->unwatch(watcher_);
    runner_->cancel_all("control server shutting down");
  }

  TaskRunner& runner() { return *runner_; }

 private:
  void add_watcher(const std::string& run_id, const std::shared_ptr<ClientChannel>& c) {
    std::lock_guard l(m_);
    auto& v = watchers_[run_id];
    for (const auto& w : v) {
      if (w.get() == c.get()) return;
    }
    v.push_back(c);
  }

  void on_event(const pb::Envelope& e) {
    const std::string& run_id =
        e.has_task_progress() ? e.task_progress().run_id() : e.task_result().run_id();
    std::vector<std::shared_ptr<ClientChannel>> targets;
    {
      std::lock_guard l(m_);
      auto it = watchers_.find(run_id);
      if (it == watchers_.end()) return;
      std::erase_if(it->second, [](const auto& c) { return !c->open(); });
      targets = it->second;
      if (e.has_task_result()) watchers_.erase(it);
    }
    for (const auto& c : targets) c->send(e);
  }

  config::Config cfg_;
  Devices devices_;
  ImageLinkFrameSource frames_;
  DeviceHub hub_;
  ServoSession servo_session_;  ///< what the servo runs leave for the next; outlives the runner
  TaskRegistry registry_;
  std::unique_ptr<TaskRunner> runner_;
  int watcher_ = 0;
  std::atomic<bool> stopped_{false};
  std::mutex m_;
  std::map<std::string, std::vector<std::shared_ptr<ClientChannel>>> watchers_;
  Worker worker_;
};

}  // namespace

void add_task_registration(TaskRegistration fn) { registrations().push_back(fn); }

hw::Nv40Config nv40_config(const config::Config::Devices& cfg) {
  hw::Nv40Config c;
  for (std::size_t a = 0; a < 3; ++a) {
    c.limits[a] = {cfg.stage_min_v[a], cfg.stage_max_v[a], cfg.stage_max_step_v[a]};
  }
  return c;
}

core::Result<std::unique_ptr<control_server::TaskService>> make_runner_task_service(
    control_server::ImageLink& link, const control_server::ControlServerOptions& opts) {
  config::Config cfg;
  if (!opts.config_file.empty()) {
    auto c = config::load_config(opts.config_file);
    if (!c) return c.error();
    cfg = std::move(*c);
  }
  auto devices = open_devices(cfg.devices);
  if (!devices) return devices.error();
  auto svc = std::make_unique<RunnerTaskService>(link, std::move(cfg), std::move(*devices));
  if (auto st = svc->init()) return st;
  return std::unique_ptr<control_server::TaskService>(std::move(svc));
}

TaskRunner* runner_of(control_server::TaskService& service) {
  auto* s = dynamic_cast<RunnerTaskService*>(&service);
  return s != nullptr ? &s->runner() : nullptr;
}

}  // namespace semservo::tasks
