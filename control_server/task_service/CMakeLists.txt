# semservo::task_service: the runner behind the control server's task seam, with auth checks.
semservo_add_library(task_service
  SOURCES
    service.cpp
    task_service_factory.cpp
  DEPS
    semservo::tasks
    semservo::auth
    semservo::config
    semservo::control_server
    semservo::net
    semservo::hw
  PRIVATE_DEPS
    spdlog::spdlog
    fmt::fmt
)
