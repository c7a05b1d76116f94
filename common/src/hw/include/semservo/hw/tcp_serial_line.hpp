#pragma once
/// A SerialLine through a serial-to-TCP bridge (a terminal server, ser2net, a USB-serial box on
/// the SEM PC's network): the same bytes as the serial port, carried by one TCP connection.
#include <chrono>
#include <memory>
#include <string>

#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

/// Connects in open() (within `connect_timeout`), not here; path() is "tcp:HOST:PORT". A peer
/// that closes the connection reads as a hang-up (unavailable), like a serial line that drops.
std::unique_ptr<SerialLine> make_tcp_serial_line(
    std::string host, unsigned short port,
    std::chrono::milliseconds connect_timeout = std::chrono::milliseconds(3000));

}  // namespace semservo::hw
