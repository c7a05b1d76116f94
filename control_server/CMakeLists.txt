# control_server: image-server link, client service, task seam (library + daemon).
add_subdirectory(tasks)  # semservo::tasks: task runner, run directories, built-in tasks
add_subdirectory(task_service)  # semservo::task_service: the runner behind the task seam
add_subdirectory(dashboard)  # semservo::dashboard: the web dashboard (HTTP + WebSocket)

semservo_add_library(control_server
  SOURCES
    src/control_server.cpp
    src/image_link.cpp
    src/task_service.cpp
  DEPS
    semservo::net
    semservo::core
    semservo::auth
    semservo::config
  PRIVATE_DEPS
    spdlog::spdlog
    fmt::fmt
)

semservo_add_executable(semservo-control-server
  SOURCES src/main.cpp
  DEPS semservo::control_server semservo::dashboard semservo::task_service CLI11::CLI11 spdlog::spdlog)
