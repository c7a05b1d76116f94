# scripts/check-layering: passes on the tree, fails naming file:line and the rule on an include
# planted in a copy of the sources (one per rule). Plain Python 3, no packages.
find_package(Python3 REQUIRED COMPONENTS Interpreter)
add_test(NAME check_layering
  COMMAND Python3::Interpreter ${CMAKE_CURRENT_SOURCE_DIR}/test_check_layering.py
    --source ${PROJECT_SOURCE_DIR} --out ${CMAKE_CURRENT_BINARY_DIR}/out)
set_tests_properties(check_layering PROPERTIES TIMEOUT 120 LABELS "unit;layering")
