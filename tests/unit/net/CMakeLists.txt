semservo_add_test(test_net
  SOURCES test_framing.cpp test_session.cpp
  DEPS semservo::net semservo_test_support)
