# tools/fake_devices: fake serial devices on pseudo-terminals, optionally wired to the simulated
# World (the adapters are semservo/sim/plants.hpp in semservo::sim).

semservo_add_executable(semservo-fake-devices
  SOURCES
    main.cpp
  DEPS
    semservo::sim
    semservo::hw
    CLI11::CLI11
    fmt::fmt
)
