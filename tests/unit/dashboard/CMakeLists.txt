semservo_add_test(test_dashboard SOURCES test_http_util.cpp DEPS semservo::dashboard)
