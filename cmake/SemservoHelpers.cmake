# semservo_add_library(NAME SOURCES ... DEPS ... [PRIVATE_DEPS ...])
# Defines library semservo_NAME with alias semservo::NAME and the project's warnings. Its public
# include directory is the module's own `include/` folder next to its CMakeLists.txt (headers as
# include/semservo/<module>/x.hpp), and only that one: a file sees another module's headers only
# when its target links that module, so an undeclared dependency fails to compile.
# Sources are listed explicitly, never globbed.
function(semservo_warnings target)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wpedantic -Wno-unused-parameter)
  if(SEMSERVO_WERROR)
    target_compile_options(${target} PRIVATE -Werror)
  endif()
endfunction()

function(semservo_add_library name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS;PRIVATE_DEPS" ${ARGN})
  add_library(semservo_${name} STATIC ${ARG_SOURCES})
  add_library(semservo::${name} ALIAS semservo_${name})
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/include)
    target_include_directories(semservo_${name} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  endif()
  target_link_libraries(semservo_${name} PUBLIC ${ARG_DEPS} PRIVATE ${ARG_PRIVATE_DEPS})
  set_target_properties(semservo_${name} PROPERTIES POSITION_INDEPENDENT_CODE ON)
  semservo_warnings(semservo_${name})
endfunction()

# semservo_add_executable(NAME SOURCES ... DEPS ...)
function(semservo_add_executable name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS})
  semservo_warnings(${name})
endfunction()

# semservo_add_test(NAME SOURCES ... DEPS ...): a Catch2 executable whose cases CTest discovers.
function(semservo_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  # catch_discover_tests splits a case name at ';' into names that match nothing, and such a
  # CTest entry passes without running anything: refuse those names here.
  foreach(src IN LISTS ARG_SOURCES)
    file(STRINGS ${CMAKE_CURRENT_SOURCE_DIR}/${src} bad REGEX "TEST_CASE\\(\"[^\"]*;")
    if(bad)
      message(FATAL_ERROR "${CMAKE_CURRENT_SOURCE_DIR}/${src}: a TEST_CASE name contains ';', which CTest "
                          "cannot run (it splits the name); use ',' instead")
    endif()
  endforeach()
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE semservo_test_main ${ARG_DEPS})
  semservo_warnings(${name})
  # -w NoTests: an entry whose name matches no case fails instead of passing empty.
  catch_discover_tests(${name} WORKING_DIRECTORY ${PROJECT_SOURCE_DIR} EXTRA_ARGS -w NoTests
    PROPERTIES ENVIRONMENT "SEMSERVO_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
endfunction()

# semservo_add_benchmark(NAME SOURCES ... DEPS ... [SMOKE_FILTER regex]): a Google Benchmark
# program under tools/bench. It is also listed for its smoke test (semservo_add_benchmark_smokes).
function(semservo_add_benchmark name)
  cmake_parse_arguments(ARG "" "SMOKE_FILTER" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE benchmark::benchmark ${ARG_DEPS})
  semservo_warnings(${name})
  set_property(GLOBAL APPEND PROPERTY SEMSERVO_BENCHMARKS ${name})
  set_property(GLOBAL PROPERTY SEMSERVO_BENCHMARK_SMOKE_FILTER_${name} "${ARG_SMOKE_FILTER}")
endfunction()

# One smoke test `bench_smoke.NAME` (label bench_smoke) per benchmark program: every row (or those
# its SMOKE_FILTER selects) once with a tiny min_time and SEMSERVO_BENCH_SMOKE=1, so a broken
# benchmark or a peer row that cannot be measured (the program exits non-zero) fails the suite.
# The figures of a smoke run mean nothing. Called where testing is enabled (tests/).
function(semservo_add_benchmark_smokes)
  get_property(names GLOBAL PROPERTY SEMSERVO_BENCHMARKS)
  foreach(name IN LISTS names)
    get_property(f GLOBAL PROPERTY SEMSERVO_BENCHMARK_SMOKE_FILTER_${name})
    set(filter)
    if(f)
      set(filter "--benchmark_filter=${f}")
    endif()
    add_test(NAME bench_smoke.${name} COMMAND ${name} --benchmark_min_time=0.001 ${filter})
    set_tests_properties(bench_smoke.${name} PROPERTIES LABELS bench_smoke TIMEOUT 120
      ENVIRONMENT SEMSERVO_BENCH_SMOKE=1)
  endforeach()
  # A peer row that cannot be measured makes its program exit 1, saying so.
  if(TARGET bench_quality)
    add_test(NAME bench_smoke.peer_failure_exits_nonzero COMMAND sh -c
      "out=$(\"$0\" --benchmark_filter=BM_Peer_SnrDefault --benchmark_min_time=0.001 2>&1); rc=$?; echo \"$out\"; [ $rc -eq 1 ] && echo \"$out\" | grep -q 'could not be measured'"
      $<TARGET_FILE:bench_quality>)
    set_tests_properties(bench_smoke.peer_failure_exits_nonzero PROPERTIES LABELS bench_smoke
      TIMEOUT 60 ENVIRONMENT "SEMSERVO_BENCH_SMOKE=1;SEMSERVO_BENCH_BREAK_PEER=1")
  endif()
endfunction()
