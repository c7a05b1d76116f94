semservo_add_test(test_auth
  SOURCES test_auth.cpp
  DEPS semservo::auth
)
