# tests/unit/registration
semservo_add_test(test_registration
  SOURCES test_registration.cpp test_warp_drift_model.cpp
  DEPS semservo::vision opencv_imgcodecs)
