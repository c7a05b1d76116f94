# tests/unit/vision: the micro-handling part and finger locator (issue L)
semservo_add_test(test_part_locator
  SOURCES
    test_part_locator.cpp
  DEPS
    semservo::vision
)
