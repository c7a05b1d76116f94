#include <stdexcept>

#include "semservo/control_server/control_server.hpp"
#include "semservo/control_server/task_service.hpp"
#include "semservo/tasks/service.hpp"

namespace semservo::control_server {

std::unique_ptr<TaskService> make_task_service(ImageLink& link, const ControlServerOptions& opts) {
  auto svc = tasks::make_runner_task_service(link, opts);
  if (!svc) throw std::runtime_error(svc.error().message());
  return std::move(*svc);
}

}  // namespace semservo::control_server
