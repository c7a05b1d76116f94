# semservo::runs: reading run directories back (list, find) and "k=v" parameter text; shared by
# the task runner, which writes the runs, and the CLI, which shows them; pick-and-place's
# placement and phases (placement.hpp), read by the CLI and the dashboard.
semservo_add_library(runs
  SOURCES
    run_index.cpp
    param_value.cpp
    placement.cpp
  DEPS
    semservo::core
    nlohmann_json::nlohmann_json
  PRIVATE_DEPS
    fmt::fmt
)
