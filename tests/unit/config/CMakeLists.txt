semservo_add_test(test_config
  SOURCES test_config.cpp
  DEPS semservo::config semservo::image_server semservo::control_server
)
# --print-config on the daemons and the CLI: TOML that loads back, exit 0.
semservo_add_test(test_print_config
  SOURCES test_print_config.cpp
  DEPS semservo::config
)
target_compile_definitions(test_print_config PRIVATE
  SEMSERVO_IMAGE_SERVER_BIN="$<TARGET_FILE:semservo-image-server>"
  SEMSERVO_CONTROL_SERVER_BIN="$<TARGET_FILE:semservo-control-server>"
  SEMSERVO_CLI_BIN="$<TARGET_FILE:semservo>")
add_dependencies(test_print_config semservo-image-server semservo-control-server semservo)
