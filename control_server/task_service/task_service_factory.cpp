#include <stdexcept>

#include "semservo/tasks/service.hpp"

namespace semservo::tasks {

std::unique_ptr<control_server::TaskService> make_task_service(
    control_server::ImageLink& link, const control_server::ControlServerOptions& opts) {
  auto svc = make_runner_task_service(link, opts);
  if (!svc) throw std::runtime_error(svc.error().message());
  return std::move(*svc);
}

}  // namespace semservo::tasks
