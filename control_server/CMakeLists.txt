# control_server: image-server link, client service, task seam (library + daemon).
add_subdirectory(tasks)  # semservo::tasks: task runner, run directories, built-in tasks
add_subdirectory(dashboard)  # semservo::dashboard: the web dashboard (HTTP + WebSocket)

semservo_add_library(control_server
  SOURCES
    src/control_server.cpp
    src/image_link.cpp
    src/task_service.cpp
    src/task_service_factory.cpp
  DEPS
    semservo::net
    semservo::core
    semservo::auth
    semservo::config
    semservo::task_service
  PRIVATE_DEPS
    spdlog::spdlog
    fmt::fmt
)
target_include_directories(semservo_control_server PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)

semservo_add_executable(semservo-control-server
  SOURCES src/main.cpp
  DEPS semservo::control_server semservo::dashboard semservo::task_service CLI11::CLI11 spdlog::spdlog)
