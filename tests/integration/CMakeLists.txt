semservo_add_test(test_integration_daemons SOURCES test_daemons.cpp DEPS semservo_test_support semservo::experiment_rigs)
semservo_add_test(test_integration_tasks SOURCES tasks_runner.cpp
  DEPS semservo_test_support semservo::image_server semservo::control_server semservo::client_tasks semservo::auth semservo::tasks semservo::task_service semservo::hw)
target_compile_definitions(test_integration_tasks PRIVATE SEMSERVO_CONTROL_SERVER_BIN="$<TARGET_FILE:semservo-control-server>")
add_dependencies(test_integration_tasks semservo-control-server)
semservo_add_test(test_integration_servo SOURCES tasks_servo.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::task_service semservo::auth semservo::sim)
semservo_add_test(test_faults_servo SOURCES faults_servo.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::task_service semservo::auth semservo::sim fmt::fmt)
semservo_add_test(test_faults SOURCES faults_serial.cpp faults_disk.cpp faults_image_server.cpp faults_sim_connection.cpp DEPS semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::hw fmt::fmt)
# The Python client against a daemon pair (its sources live in client_lib/python).
add_subdirectory(${PROJECT_SOURCE_DIR}/client_lib/python ${CMAKE_CURRENT_BINARY_DIR}/python_client)
semservo_add_test(test_integration_tasks_focus SOURCES tasks_focus.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::auth semservo::tasks semservo::task_service semservo::sim semservo::io)
semservo_add_test(test_integration_tasks_drift SOURCES tasks_drift.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::auth semservo::tasks semservo::task_service semservo::sim)
# TLS on every link, with certificates made at test time (OpenSSL's API).
semservo_add_test(test_integration_tls SOURCES test_tls.cpp
  DEPS semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::auth
       OpenSSL::Crypto)
target_include_directories(test_integration_tls PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
target_compile_definitions(test_integration_tls PRIVATE SEMSERVO_CONTROL_SERVER_BIN="$<TARGET_FILE:semservo-control-server>")
add_dependencies(test_integration_tls semservo-control-server)
# --print-config on the daemons and the CLI: TOML that loads back, exit 0.
semservo_add_test(test_print_config SOURCES test_print_config.cpp
  DEPS semservo::config semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::auth)
target_compile_definitions(test_print_config PRIVATE
  SEMSERVO_IMAGE_SERVER_BIN="$<TARGET_FILE:semservo-image-server>"
  SEMSERVO_CONTROL_SERVER_BIN="$<TARGET_FILE:semservo-control-server>"
  SEMSERVO_CLI_BIN="$<TARGET_FILE:semservo>")
add_dependencies(test_print_config semservo-image-server semservo-control-server semservo)
semservo_add_test(test_integration_tasks_stig SOURCES tasks_stig.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::auth semservo::tasks semservo::task_service semservo::sim semservo::vision fmt::fmt)
# The tasks over the external-scan backend (simulated DAQ, RemCon32 driver and fake) vs sim.
semservo_add_test(test_integration_external_scan SOURCES tasks_external_scan.cpp DEPS semservo::image_server semservo::control_server semservo::client_tasks semservo::auth semservo::tasks semservo::task_service semservo::sim)
semservo_add_test(test_faults_external_scan SOURCES faults_external_scan.cpp DEPS semservo_test_support semservo::image_server semservo::sim semservo::hw)
semservo_add_test(test_integration_pick_place SOURCES tasks_pick_place.cpp DEPS semservo::tasks semservo::sim semservo::hw fmt::fmt)
semservo_add_test(test_faults_pick_place SOURCES faults_pick_place.cpp DEPS semservo::tasks semservo::sim semservo::hw fmt::fmt)
