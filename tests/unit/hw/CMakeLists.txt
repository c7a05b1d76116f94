# tests/unit/hw: SEM parameter specs, the scan step in every backend, and the serial drivers
# against their fakes over pseudo-terminal pairs (also wired to the simulated World)
semservo_add_test(test_hw_params SOURCES test_scan_params.cpp DEPS semservo::hw)
semservo_add_test(test_hw_scan_step SOURCES test_scan_step.cpp DEPS semservo::sim semservo::image_server opencv_imgproc)
semservo_add_test(test_devices_nv40 SOURCES test_nv40.cpp DEPS semservo::hw)
semservo_add_test(test_devices_mm3a_gripper SOURCES test_mm3a_gripper.cpp DEPS semservo::hw)
semservo_add_test(test_devices_on_sim SOURCES test_fake_on_sim.cpp DEPS semservo::sim semservo::hw)
semservo_add_test(test_hw_comedi SOURCES test_comedi_plan.cpp DEPS semservo::hw)
# the comedi DAQ's device code against a comedilib stand-in linked in place of libcomedi
semservo_add_test(test_hw_comedi_device SOURCES test_comedi_device.cpp fake_comedilib.cpp DEPS semservo::hw)
semservo_add_test(test_remcon_protocol SOURCES test_remcon_protocol.cpp DEPS semservo::hw)
semservo_add_test(test_remcon_column SOURCES test_remcon_column.cpp DEPS semservo::hw)
semservo_add_test(test_remcon_tcp SOURCES test_remcon_tcp.cpp DEPS semservo::hw Boost::headers)
semservo_add_test(test_remcon_on_sim SOURCES test_remcon_on_sim.cpp DEPS semservo::sim semservo::hw semservo::image_server nlohmann_json::nlohmann_json)
