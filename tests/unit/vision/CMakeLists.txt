# tests/unit/vision: the micro-handling part and finger locator (issue L)
semservo_add_test(test_part_locator
  SOURCES
    test_part_locator.cpp
  DEPS
    semservo::vision
)
# Against the simulated SEM's truth (its height map, the gripper's geometry).
semservo_add_test(test_part_locator_sim
  SOURCES
    test_part_locator_sim.cpp
  DEPS
    semservo::vision
    semservo::sim
)
