# tests/unit/tasks
semservo_add_test(test_tasks
  SOURCES test_tasks.cpp
  DEPS semservo::tasks opencv_imgcodecs opencv_imgproc
)
target_include_directories(test_tasks PRIVATE ${PROJECT_SOURCE_DIR}/tests/support)
semservo_add_test(test_quality_gate
  SOURCES test_quality_gate.cpp
  DEPS semservo::tasks semservo::sim
)
