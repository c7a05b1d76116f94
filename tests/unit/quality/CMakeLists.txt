# tests/unit/quality: SNR estimators, sharpness functions, quality monitor
semservo_add_test(test_quality
  SOURCES
    test_sharpness.cpp
    test_snr.cpp
    test_quality_monitor.cpp
    test_snr_sim.cpp
    test_snr_lines.cpp
    test_snr_structure.cpp
  DEPS
    semservo::vision
    semservo::sim
    semservo::io
    opencv_imgcodecs
)
# The CLI as a user runs it (separate binary so the library tests do not depend on the CLI).
semservo_add_test(test_quality_cli
  SOURCES
    test_cli_quality.cpp
  DEPS
    opencv_core
    opencv_imgproc
    opencv_imgcodecs
    nlohmann_json::nlohmann_json
)
target_compile_definitions(test_quality_cli PRIVATE SEMSERVO_CLI_PATH="$<TARGET_FILE:semservo>")
add_dependencies(test_quality_cli semservo)
