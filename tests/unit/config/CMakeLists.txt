semservo_add_test(test_config
  SOURCES test_config.cpp
  DEPS semservo::config semservo::image_server semservo::control_server
)
target_include_directories(test_config PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
