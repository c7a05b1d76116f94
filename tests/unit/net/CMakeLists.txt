semservo_add_test(test_net
  SOURCES test_framing.cpp test_session.cpp test_publish.cpp
  DEPS semservo::net semservo_test_support)
