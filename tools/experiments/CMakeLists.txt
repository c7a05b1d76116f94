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
