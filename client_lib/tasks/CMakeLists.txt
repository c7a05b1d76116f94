# semservo::client_tasks: the task and device API of the C++ client.
semservo_add_library(client_tasks
  SOURCES
    src/tasks.cpp
  DEPS
    semservo::client
    semservo::net
  PRIVATE_DEPS
    fmt::fmt
)
