# scripts/bench_to_md.py: targets met / missed computed from the JSON, peer rows, prose kept.
find_program(SEMSERVO_BENCH_PYTHON3 python3)
add_test(NAME bench_smoke.bench_to_md
  COMMAND ${SEMSERVO_BENCH_PYTHON3} ${CMAKE_CURRENT_SOURCE_DIR}/test_bench_to_md.py
    ${CMAKE_CURRENT_BINARY_DIR}/out)
set_tests_properties(bench_smoke.bench_to_md PROPERTIES TIMEOUT 60 LABELS bench_smoke)
