# The demo's scoring (scripts/demo_tasks.py): limits that can fail a step, has_task's wording.
find_program(SEMSERVO_DEMO_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT SEMSERVO_DEMO_PYTHON3)
  find_program(SEMSERVO_DEMO_PYTHON3 python3)
endif()
add_test(NAME demo_scoring
  COMMAND ${SEMSERVO_DEMO_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/test_demo_scoring.py
    --build ${PROJECT_BINARY_DIR} --out ${CMAKE_CURRENT_BINARY_DIR}/out)
set_tests_properties(demo_scoring PROPERTIES TIMEOUT 120 LABELS "integration;demo")
