semservo_add_test(test_core SOURCES test_frame_queue.cpp test_error.cpp DEPS semservo::core)
