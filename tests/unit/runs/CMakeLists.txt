# tests/unit/runs: reading what runs leave behind (pick-and-place's placement and phases).
semservo_add_test(test_runs_placement SOURCES test_placement.cpp DEPS semservo::runs nlohmann_json::nlohmann_json)
