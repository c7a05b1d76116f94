# The Python client: tested against a daemon pair it starts (python3-protobuf from Debian).
find_program(SEMSERVO_PYTHON3 python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(NOT SEMSERVO_PYTHON3)
  find_program(SEMSERVO_PYTHON3 python3)
endif()
add_test(NAME python_client
  COMMAND ${SEMSERVO_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/test_semservo_client.py
    --image-server $<TARGET_FILE:semservo-image-server>
    --control-server $<TARGET_FILE:semservo-control-server>
    --python-path ${PROJECT_BINARY_DIR}/python)
set_tests_properties(python_client PROPERTIES TIMEOUT 120 LABELS "integration;python")
# Client.pick_and_place() and `semservo run pick-and-place` against a fake control server the
# test starts (no daemons).
add_test(NAME python_client_pick_and_place
  COMMAND ${SEMSERVO_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/test_pick_and_place.py
    --python-path ${PROJECT_BINARY_DIR}/python --cli $<TARGET_FILE:semservo>)
set_tests_properties(python_client_pick_and_place PROPERTIES TIMEOUT 60 LABELS "unit;python")
