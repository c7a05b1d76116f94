# semservo::net: framing, sessions, servers and client connections (Boost.Asio coroutines).
semservo_add_library(net
  SOURCES
    framing.cpp
    convert.cpp
    endpoint.cpp
    session.cpp
    server.cpp
    connection.cpp
  DEPS
    semservo::core
    semservo::hw
    semservo::proto
    Boost::boost
    spdlog::spdlog
    fmt::fmt
    Threads::Threads
)
