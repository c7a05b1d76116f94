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
target_include_directories(semservo_client PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
add_subdirectory(tasks)  # semservo::client_tasks: task and device API
