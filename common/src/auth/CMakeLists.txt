semservo_add_library(auth
  SOURCES
    auth.cpp
    permissions.cpp
    config.cpp
    net_auth.cpp
  DEPS
    semservo::core
    semservo::proto
    semservo::net
    semservo::hw  # config.hpp: the [devices] defaults are the NV 40/3 output range
  PRIVATE_DEPS
    OpenSSL::Crypto
    tomlplusplus::tomlplusplus
    fmt::fmt
    spdlog::spdlog
)
