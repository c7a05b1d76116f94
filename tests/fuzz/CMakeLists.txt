# libFuzzer targets (configured with -DSEMSERVO_FUZZ=ON and clang; see cmake/SemservoFuzz.cmake).
# scripts/fuzz builds them in build-fuzz and runs each on its seed corpus in corpus/<target>/.
function(semservo_add_fuzzer name)
  cmake_parse_arguments(ARG "" "" "DEPS" ${ARGN})
  add_executable(${name} ${name}.cpp)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(${name} PRIVATE ${ARG_DEPS})
  target_link_options(${name} PRIVATE -fsanitize=fuzzer)
  semservo_warnings(${name})
endfunction()

semservo_add_fuzzer(fuzz_framing DEPS semservo::net)
semservo_add_fuzzer(fuzz_image_server DEPS semservo::image_server spdlog::spdlog)
semservo_add_fuzzer(fuzz_control_server
  DEPS semservo::control_server semservo::image_server semservo::task_service spdlog::spdlog)
semservo_add_fuzzer(fuzz_nv40 DEPS semservo::hw)
semservo_add_fuzzer(fuzz_mm3a DEPS semservo::hw)
semservo_add_fuzzer(fuzz_config DEPS semservo::config semservo::image_server semservo::control_server)
semservo_add_fuzzer(fuzz_image_file DEPS semservo::io semservo::vision opencv_imgcodecs opencv_imgproc)

# Writes the seed corpora (run once by hand after protocol changes: fuzz_seeds <corpus dir>).
add_executable(fuzz_seeds fuzz_seeds.cpp)
target_include_directories(fuzz_seeds PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(fuzz_seeds PRIVATE semservo::net semservo::io opencv_core opencv_imgcodecs)
