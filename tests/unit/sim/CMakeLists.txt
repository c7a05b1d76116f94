# tests/unit/sim: the simulated SEM against its ground truth
semservo_add_test(test_sim SOURCES test_sim_world.cpp test_sim_faults.cpp test_sim_signal.cpp test_sim_scan.cpp test_sim_artefacts.cpp test_sim_astigmatism.cpp DEPS semservo::sim opencv_imgproc nlohmann_json::nlohmann_json)
# Its own executable: the check needs a process in which nothing built the noise table yet.
semservo_add_test(test_sim_handling SOURCES test_sim_handling.cpp test_sim_handling_world.cpp DEPS semservo::sim opencv_imgproc nlohmann_json::nlohmann_json)
semservo_add_test(test_sim_exit SOURCES test_sim_exit.cpp DEPS semservo::sim)
semservo_add_test(test_sim_daq SOURCES test_sim_daq.cpp test_scan_calibration.cpp DEPS semservo::sim semservo::vision opencv_imgproc)
semservo_add_test(test_sim_daq_scan_plan SOURCES test_sim_daq_scan_plan.cpp DEPS semservo::sim semservo::scan semservo::vision opencv_imgproc)
semservo_add_test(test_cli_scan_geometry SOURCES test_cli_scan_geometry.cpp DEPS semservo::sim semservo::scan semservo::vision opencv_imgproc opencv_imgcodecs nlohmann_json::nlohmann_json)
target_compile_definitions(test_cli_scan_geometry PRIVATE SEMSERVO_CLI_PATH="$<TARGET_FILE:semservo>")
add_dependencies(test_cli_scan_geometry semservo)
