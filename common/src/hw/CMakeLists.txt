# comedilib (Debian libcomedi-dev): the external scan's DAQ; only comedi_daq.cpp includes it.
find_library(COMEDI_LIBRARY comedi REQUIRED)
find_path(COMEDI_INCLUDE_DIR comedilib.h REQUIRED)
semservo_add_library(hw
  SOURCES
    scan_params.cpp
    device.cpp
    asio_serial_line.cpp
    serial_exchange.cpp
    nv40_serial_stage.cpp
    plants.cpp
    pty_fake_device.cpp
    fake_nv40.cpp
    mm3a_serial_manipulator.cpp
    fake_mm3a.cpp
    ftg32_daq_gripper.cpp
    daq.cpp
    comedi_plan.cpp
    comedi_daq.cpp
    tcp_serial_line.cpp
    remcon_protocol.cpp
    remcon_column.cpp
    fake_remcon32.cpp
    serial_daq.cpp
  DEPS
    semservo::core
    Boost::headers
    Threads::Threads
  PRIVATE_DEPS
    ${COMEDI_LIBRARY}
)
target_include_directories(semservo_hw PRIVATE ${COMEDI_INCLUDE_DIR})
