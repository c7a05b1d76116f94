semservo_add_test(test_hw_params SOURCES test_scan_params.cpp DEPS semservo::hw)
