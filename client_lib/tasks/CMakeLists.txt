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
target_include_directories(semservo_client_tasks PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
