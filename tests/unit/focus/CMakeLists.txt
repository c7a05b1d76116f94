# tests/unit/focus
semservo_add_test(test_focus
  SOURCES
    test_autofocus_synthetic.cpp
    test_focus_stack.cpp
  DEPS
    semservo::control
    semservo::vision
    opencv_imgcodecs
)
