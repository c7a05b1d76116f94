# tests/unit/tasks
semservo_add_test(test_tasks
  SOURCES test_tasks.cpp
  DEPS semservo::tasks opencv_imgcodecs opencv_imgproc
)
semservo_add_test(test_quality_gate
  SOURCES test_quality_gate.cpp
  DEPS semservo::tasks semservo::sim
)
semservo_add_test(test_lease_cancel
  SOURCES test_lease_cancel.cpp
  DEPS semservo::tasks
)
