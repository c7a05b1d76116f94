# tests/unit/quality: SNR estimators, sharpness functions, quality monitor
semservo_add_test(test_quality
  SOURCES
    test_sharpness.cpp
    test_snr.cpp
    test_quality_monitor.cpp
  DEPS
    semservo::vision
    opencv_imgcodecs
)
