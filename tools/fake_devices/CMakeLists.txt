# tools/fake_devices: fake serial devices on pseudo-terminals, and the adapters that wire the
# fakes to the simulated World.
add_library(semservo_sim_plants INTERFACE)
add_library(semservo::sim_plants ALIAS semservo_sim_plants)
target_include_directories(semservo_sim_plants INTERFACE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(semservo_sim_plants INTERFACE semservo::hw semservo::sim)

semservo_add_executable(semservo-fake-devices
  SOURCES
    main.cpp
  DEPS
    semservo::sim_plants
    CLI11::CLI11
    fmt::fmt
)
