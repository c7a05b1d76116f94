# tests/support: shared test helpers.
add_library(semservo_test_support STATIC loopback_rig.cpp)
target_include_directories(semservo_test_support PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(semservo_test_support PUBLIC
  semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::net Catch2::Catch2)
semservo_warnings(semservo_test_support)
