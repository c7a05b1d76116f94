# One program per experiment family; scripts/experiments runs them and writes docs/results/.
semservo_add_executable(quality_experiments SOURCES quality_experiments.cpp
  DEPS semservo::vision semservo::sim semservo::io opencv_imgcodecs)
target_compile_definitions(quality_experiments PRIVATE SEMSERVO_SOURCE_DIR_DEFAULT="${PROJECT_SOURCE_DIR}")
semservo_add_executable(drift_experiments SOURCES drift_experiments.cpp DEPS semservo::vision semservo::sim semservo::io opencv_imgcodecs)
target_compile_definitions(drift_experiments PRIVATE SEMSERVO_SOURCE_DIR_DEFAULT="${PROJECT_SOURCE_DIR}")
semservo_add_executable(servo_experiments SOURCES servo_experiments.cpp
  DEPS semservo::control semservo::vision semservo::sim semservo::io opencv_imgcodecs CLI11::CLI11)
semservo_add_executable(focus_experiments SOURCES focus_experiments.cpp DEPS semservo::control semservo::vision semservo::sim semservo::io opencv_imgcodecs)
semservo_add_executable(sim_experiments SOURCES sim_experiments.cpp DEPS semservo::sim)
semservo_add_executable(large_frame_experiment SOURCES large_frame_experiment.cpp
  DEPS semservo::image_server semservo::control_server semservo::task_service semservo::client semservo::sim)
