# semservo-soak: long run under load, faults and misbehaving clients (scripts/soak runs it).
semservo_add_executable(semservo-soak
  SOURCES soak.cpp
  DEPS semservo::client semservo::control_server semservo::task_service semservo::net
       CLI11::CLI11 spdlog::spdlog fmt::fmt)
