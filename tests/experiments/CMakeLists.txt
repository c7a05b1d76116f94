# Smoke runs of the experiment programs, so they cannot rot between `./run experiments`.
# visp_servo_experiment (built only where ViSP is found): a tiny configuration (coarse hysteresis
# sweep, one 2 px start offset in two directions); it fails when the ViSP row was not measured or
# when a law (ViSP's included) does not converge by the simulator's truth from that offset.
if(TARGET visp_servo_experiment)
  add_test(NAME visp_servo_experiment_smoke
    COMMAND visp_servo_experiment --smoke --expect-converge-px 2
      --out ${CMAKE_CURRENT_BINARY_DIR}/visp_smoke)
  set_tests_properties(visp_servo_experiment_smoke PROPERTIES TIMEOUT 120
    LABELS "experiments")
endif()
