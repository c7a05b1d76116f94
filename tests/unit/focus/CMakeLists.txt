# tests/unit/focus
semservo_add_test(test_focus
  SOURCES
    test_autofocus_synthetic.cpp
    test_focus_stack.cpp
  DEPS
    semservo::control
    semservo::vision
    opencv_imgcodecs
)
# Against the simulator's ground truth; the rig is the one the focus experiments use.
semservo_add_test(test_focus_sim
  SOURCES
    test_autofocus_sim.cpp
  DEPS
    semservo::control
    semservo::vision
    semservo::sim
    semservo::experiment_rigs
)
