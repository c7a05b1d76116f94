# tests/unit/registration
semservo_add_test(test_registration
  SOURCES test_registration.cpp test_warp_drift_model.cpp test_registration_sim.cpp
    test_registration_jitter.cpp test_doc_section.cpp test_registration_cache.cpp
  DEPS semservo::vision semservo::sim semservo::io semservo::experiment_rigs opencv_imgcodecs)
