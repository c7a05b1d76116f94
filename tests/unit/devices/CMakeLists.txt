# tests/unit/devices: serial drivers against their fakes over pseudo-terminal pairs
semservo_add_test(test_devices_nv40 SOURCES test_nv40.cpp DEPS semservo::hw)
semservo_add_test(test_devices_mm3a_gripper SOURCES test_mm3a_gripper.cpp DEPS semservo::hw)
semservo_add_test(test_control_hysteresis SOURCES test_hysteresis.cpp DEPS semservo::control)
semservo_add_test(test_control_servo SOURCES test_servo_laws.cpp DEPS semservo::control semservo::vision)
semservo_add_test(test_devices_on_sim SOURCES test_fake_on_sim.cpp DEPS semservo::sim semservo::hw)
semservo_add_test(test_control_hysteresis_sim SOURCES test_hysteresis_sim.cpp DEPS semservo::control semservo::sim)
