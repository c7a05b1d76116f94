# tests/unit/scan: the external scan generator (plan geometry and timing, voltage safety over
# random parameters, pixel reduction round trips, field calibration files)
semservo_add_test(test_scan_plan SOURCES test_scan_plan.cpp DEPS semservo::scan)
semservo_add_test(test_scan_safety SOURCES test_scan_safety.cpp DEPS semservo::scan)
semservo_add_test(test_scan_reducer SOURCES test_scan_reducer.cpp DEPS semservo::scan opencv_core)
semservo_add_test(test_scan_field_calibration SOURCES test_field_calibration.cpp DEPS semservo::scan)
