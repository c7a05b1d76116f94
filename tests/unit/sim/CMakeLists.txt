# tests/unit/sim: the simulated SEM against its ground truth
semservo_add_test(test_sim SOURCES test_sim_world.cpp test_sim_faults.cpp test_sim_signal.cpp test_sim_scan.cpp test_sim_artefacts.cpp DEPS semservo::sim opencv_imgproc)
# Its own executable: the check needs a process in which nothing built the noise table yet.
semservo_add_test(test_sim_exit SOURCES test_sim_exit.cpp DEPS semservo::sim)
