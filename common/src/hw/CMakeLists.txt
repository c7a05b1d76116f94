semservo_add_library(hw
  SOURCES
    scan_params.cpp
  DEPS
    semservo::core
)
