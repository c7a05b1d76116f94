# The dashboard in headless Chromium (Debian's chromium, driven by playwright-core from the
# dashboard's node_modules in the build tree). It never skips: without node, chromium or
# playwright-core the test fails and says what is missing (scripts/install-deps installs them).
find_program(SEMSERVO_NODE node)
if(SEMSERVO_NODE)
  add_test(NAME dashboard_browser
    COMMAND ${SEMSERVO_NODE} ${CMAKE_CURRENT_SOURCE_DIR}/dashboard_test.mjs
      --image-server $<TARGET_FILE:semservo-image-server>
      --control-server $<TARGET_FILE:semservo-control-server>
      --node-modules ${SEMSERVO_DASHBOARD_NODE_DIR}/node_modules
      --out ${CMAKE_CURRENT_BINARY_DIR}/dashboard)
else()
  add_test(NAME dashboard_browser
    COMMAND sh -c "echo 'FAIL dashboard_browser cannot run: node not found at configure time (scripts/install-deps installs nodejs; then re-run cmake)'; echo '0 passed, 1 failed'; exit 1")
endif()
set_tests_properties(dashboard_browser PROPERTIES TIMEOUT 120 LABELS "integration;browser")
