# tests/unit/hw: SEM parameter specs, the scan step in every backend, and the serial drivers
# against their fakes over pseudo-terminal pairs (also wired to the simulated World)
semservo_add_test(test_hw_params SOURCES test_scan_params.cpp DEPS semservo::hw)
semservo_add_test(test_hw_scan_step SOURCES test_scan_step.cpp DEPS semservo::sim semservo::image_server opencv_imgproc)
semservo_add_test(test_devices_nv40 SOURCES test_nv40.cpp DEPS semservo::hw)
semservo_add_test(test_devices_mm3a_gripper SOURCES test_mm3a_gripper.cpp DEPS semservo::hw)
semservo_add_test(test_devices_on_sim SOURCES test_fake_on_sim.cpp DEPS semservo::sim semservo::hw)
