add_subdirectory(semservo)      # the semservo CLI
add_subdirectory(fake_devices)  # standalone fake serial devices on pseudo-terminals
add_subdirectory(experiments)   # programs that reproduce the thesis' tables and figures
add_subdirectory(soak)          # semservo-soak: long run under load and faults (scripts/soak)
if(SEMSERVO_BUILD_BENCHMARKS)
  add_subdirectory(bench)       # Google Benchmark programs
endif()
