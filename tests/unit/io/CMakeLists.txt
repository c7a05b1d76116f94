semservo_add_test(test_io SOURCES test_image_file.cpp test_plot.cpp test_ply.cpp test_rect.cpp
  DEPS semservo::io opencv_imgcodecs opencv_imgproc)
