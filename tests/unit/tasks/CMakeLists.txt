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
# Motion safety over random command sequences through the runner and the real NV 40/3 driver.
semservo_add_test(test_property_motion SOURCES test_property_motion.cpp
  DEPS semservo::tasks semservo::task_service semservo::auth semservo::hw fmt::fmt)
semservo_add_test(test_fresh_frame_gate
  SOURCES test_fresh_frame_gate.cpp
  DEPS semservo::tasks
)
semservo_add_test(test_lease_cancel
  SOURCES test_lease_cancel.cpp
  DEPS semservo::tasks
)
