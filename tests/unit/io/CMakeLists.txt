semservo_add_test(test_io SOURCES test_image_file.cpp DEPS semservo::io opencv_imgcodecs)
