# One program per experiment family; scripts/experiments runs them and writes docs/results/.

# semservo::experiment_rigs: the set-ups the experiments and the tests share (header-only:
# focus_rig.hpp, drift_rig.hpp, jitter_rig.hpp, playback_scan.hpp, doc_section.hpp). No test
# framework, so both can link it.
add_library(semservo_experiment_rigs INTERFACE)
add_library(semservo::experiment_rigs ALIAS semservo_experiment_rigs)
target_include_directories(semservo_experiment_rigs INTERFACE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(semservo_experiment_rigs INTERFACE semservo::hw semservo::sim
                      semservo::vision semservo::control)

semservo_add_executable(quality_experiments SOURCES quality_experiments.cpp
  DEPS semservo::vision semservo::sim semservo::io opencv_imgcodecs)
target_compile_definitions(quality_experiments PRIVATE SEMSERVO_SOURCE_DIR_DEFAULT="${PROJECT_SOURCE_DIR}")
semservo_add_executable(drift_experiments SOURCES drift_experiments.cpp DEPS semservo::experiment_rigs semservo::vision semservo::sim semservo::io opencv_imgcodecs)
target_compile_definitions(drift_experiments PRIVATE SEMSERVO_SOURCE_DIR_DEFAULT="${PROJECT_SOURCE_DIR}")
semservo_add_executable(servo_experiments SOURCES servo_experiments.cpp
  DEPS semservo::experiment_rigs semservo::control semservo::vision semservo::sim semservo::io opencv_imgcodecs CLI11::CLI11)
semservo_add_executable(focus_experiments SOURCES focus_experiments.cpp DEPS semservo::experiment_rigs semservo::control semservo::vision semservo::sim semservo::io opencv_imgcodecs)
semservo_add_executable(sim_experiments SOURCES sim_experiments.cpp DEPS semservo::sim semservo::vision)
semservo_add_executable(large_frame_experiment SOURCES large_frame_experiment.cpp
  DEPS semservo::experiment_rigs semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::sim)
semservo_add_executable(stig_experiments SOURCES stig_experiments.cpp DEPS semservo::sim semservo::vision)

# ViSP's photometric servo beside semservo's laws. ViSP is used by this experiment program only,
# never by the daemons or the libraries; without it the program is not built. Its config sets
# CMAKE_CXX_STANDARD 17 and adds -fopenmp to CMAKE_CXX_FLAGS: found inside a function, so neither
# leaks into this folder (the imported targets are visible here all the same).
function(semservo_find_visp)
  find_package(VISP QUIET COMPONENTS visp_core visp_visual_features visp_vs)
  set(SEMSERVO_VISP_FOUND ${VISP_FOUND} PARENT_SCOPE)
  set(SEMSERVO_VISP_LIBRARIES ${VISP_LIBRARIES} PARENT_SCOPE)
  set(SEMSERVO_VISP_INCLUDE_DIRS ${VISP_INCLUDE_DIRS} PARENT_SCOPE)
endfunction()
semservo_find_visp()
if(SEMSERVO_VISP_FOUND)
  # ViSP 3.5's headers are not C++20: its one translation unit is C++17, behind a ViSP-free header.
  add_library(experiment_visp_photometric STATIC visp_photometric.cpp)
  set_target_properties(experiment_visp_photometric PROPERTIES CXX_STANDARD 17)
  target_include_directories(experiment_visp_photometric SYSTEM PRIVATE ${SEMSERVO_VISP_INCLUDE_DIRS})
  target_link_libraries(experiment_visp_photometric PUBLIC opencv_core PRIVATE ${SEMSERVO_VISP_LIBRARIES})
  semservo_warnings(experiment_visp_photometric)
  semservo_add_executable(visp_servo_experiment SOURCES visp_servo_experiment.cpp
    DEPS semservo::experiment_rigs semservo::control semservo::vision semservo::sim CLI11::CLI11
         experiment_visp_photometric)
else()
  message(STATUS "ViSP not found (libvisp-dev): visp_servo_experiment is not built")
endif()
