# semservo::sim: the simulated SEM world (specimens, beam, scan, focus, drift, piezo stage,
# clock, faults) and its ScanController. No networking, no protobuf.
semservo_add_library(sim
  SOURCES
    random.cpp
    specimen.cpp
    piezo_stage.cpp
    drift.cpp
    scan_timeline.cpp
    raster_segment.cpp
    artefacts.cpp
    astigmatism.cpp
    detector.cpp
    world.cpp
    world_config.cpp
    world_beam.cpp
    sim_daq.cpp
  DEPS
    semservo::core
    semservo::hw
    opencv_core
    opencv_imgproc
    Eigen3::Eigen
  PRIVATE_DEPS
    tomlplusplus::tomlplusplus
    nlohmann_json::nlohmann_json
    fmt::fmt
)
