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

# semservo_add_benchmark(NAME SOURCES ... DEPS ...): a Google Benchmark program under tools/bench.
function(semservo_add_benchmark name)
  cmake_parse_arguments(ARG "" "" "SOURCES;DEPS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE benchmark::benchmark ${ARG_DEPS})
  semservo_warnings(${name})
endfunction()
