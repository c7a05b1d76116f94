semservo_add_test(test_dashboard SOURCES test_http_util.cpp test_frame_view.cpp DEPS semservo::dashboard opencv_imgproc)
