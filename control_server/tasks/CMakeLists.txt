# semservo::tasks: the task runner, run directories, plots and the built-in tasks.
semservo_add_library(tasks
  SOURCES
    params.cpp
    plot.cpp
    run_dir.cpp
    task.cpp
    runner.cpp
    device_commands.cpp
    device_tasks.cpp
    quality_tasks.cpp
    servo_tasks.cpp
    focus_tasks.cpp
    drift_tasks.cpp
  DEPS
    semservo::core
    semservo::proto
    semservo::hw
    semservo::vision
    semservo::control
    semservo::io
    nlohmann_json::nlohmann_json
    opencv_core
  PRIVATE_DEPS
    opencv_imgproc
    opencv_imgcodecs
    spdlog::spdlog
    fmt::fmt
)
target_include_directories(semservo_tasks PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)

# semservo::task_service: the runner behind the control server's task seam, with auth checks.
semservo_add_library(task_service
  SOURCES
    service.cpp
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
target_include_directories(semservo_task_service PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
