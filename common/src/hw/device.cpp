#include "semservo/hw/device.hpp"

namespace semservo::hw {

std::string_view to_string(DeviceState s) noexcept {
  switch (s) {
    case DeviceState::disconnected:
      return "disconnected";
    case DeviceState::connected:
      return "connected";
    case DeviceState::enabled:
      return "enabled";
  }
  return "unknown";
}

}  // namespace semservo::hw
