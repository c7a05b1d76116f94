# semservo::scan: the external scan generator (scan plan, waveform, pixel reducer, field
# calibration). Pure code: no Asio, protobuf or devices.
semservo_add_library(scan
  SOURCES
    scan_plan.cpp
    pixel_reducer.cpp
    field_calibration.cpp
  DEPS
    semservo::core
    opencv_core
  PRIVATE_DEPS
    fmt::fmt
    tomlplusplus::tomlplusplus
)
# No fused multiply-add: a waveform sample must be bit for bit the value the safe-range check
# bounded (ScanPlan::pixel_v), whatever -march the tree is built with.
target_compile_options(semservo_scan PRIVATE -ffp-contract=off)
