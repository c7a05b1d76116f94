semservo_add_test(test_dashboard SOURCES test_http_util.cpp test_frame_view.cpp DEPS semservo::dashboard opencv_imgproc)
# The page's pick-and-place view state (web/handling.js) under node's test runner; without node
# the test fails and says so (scripts/install-deps installs nodejs).
find_program(SEMSERVO_NODE node)
if(SEMSERVO_NODE)
  add_test(NAME dashboard_handling_js COMMAND ${SEMSERVO_NODE} --test ${CMAKE_CURRENT_SOURCE_DIR}/test_handling.mjs)
else()
  add_test(NAME dashboard_handling_js
    COMMAND sh -c "echo 'FAIL dashboard_handling_js cannot run: node not found at configure time'; echo '0 passed, 1 failed'; exit 1")
endif()
set_tests_properties(dashboard_handling_js PROPERTIES TIMEOUT 60 LABELS "unit;dashboard")
