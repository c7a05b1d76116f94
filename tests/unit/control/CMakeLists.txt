# tests/unit/control: the control laws (hysteresis models, servo laws), alone and on the simulator
semservo_add_test(test_control_hysteresis SOURCES test_hysteresis.cpp DEPS semservo::control)
semservo_add_test(test_control_servo SOURCES test_servo_laws.cpp DEPS semservo::control semservo::vision)
semservo_add_test(test_control_hysteresis_sim SOURCES test_hysteresis_sim.cpp DEPS semservo::control semservo::sim)
semservo_add_test(test_control_stigmation SOURCES test_stigmation.cpp DEPS semservo::control)
