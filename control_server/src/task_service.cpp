#include "semservo/control_server/task_service.hpp"

#include <fmt/format.h>

#include "semservo/net/convert.hpp"

namespace semservo::control_server {

void UnimplementedTaskService::handle(const net::Envelope& env,
                                      std::shared_ptr<ClientChannel> client) {
  std::string what = net::body_name(env);
  if (env.body_case() == net::Envelope::kTaskRequest)
    what = fmt::format("task '{}'", env.task_request().task());
  client->send(net::make_status(v1::UNIMPLEMENTED,
                                fmt::format("{}: this control server has no task runner yet", what),
                                env.request_id()));
}

}  // namespace semservo::control_server
