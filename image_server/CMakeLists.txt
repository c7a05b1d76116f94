# image_server: scan backend -> frame publisher, SEM parameter service (library + daemon).
semservo_add_library(image_server
  SOURCES
    src/image_server.cpp
    src/param_info.cpp
    src/backend_factory.cpp
    src/synthetic_scan_controller.cpp
    src/fake_devices_host.cpp
    src/external_scan_controller.cpp
  DEPS
    semservo::net
    semservo::auth
    semservo::config
    semservo::hw
    semservo::core
    semservo::scan
    opencv_core
  PRIVATE_DEPS
    semservo::sim
    nlohmann_json::nlohmann_json
    opencv_imgproc
    spdlog::spdlog
    fmt::fmt
)

semservo_add_executable(semservo-image-server
  SOURCES src/main.cpp
  DEPS semservo::image_server CLI11::CLI11 spdlog::spdlog)
