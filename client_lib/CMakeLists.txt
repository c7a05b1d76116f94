# client_lib: the C++ client API (semservo::client).
semservo_add_library(client
  SOURCES
    src/client.cpp
  DEPS
    semservo::net
    semservo::core
  PRIVATE_DEPS
    fmt::fmt
)
add_subdirectory(tasks)  # semservo::client_tasks: task and device API
