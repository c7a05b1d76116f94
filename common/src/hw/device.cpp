#include "semservo/hw/device.hpp"

#include <fmt/format.h>

#include "semservo/hw/device_driver.hpp"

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

core::Error device_error(const std::string& device, core::Errc code, std::string_view what) {
  return {code, fmt::format("{}: {}", device, what)};
}

core::Error not_connected_error(const std::string& device, std::string_view what) {
  return device_error(device, core::Errc::failed_precondition,
                      fmt::format("{} refused: not connected", what));
}

core::Error not_enabled_error(const std::string& device, std::string_view what, DeviceState state) {
  return device_error(
      device, core::Errc::failed_precondition,
      fmt::format("{} refused: motion is not enabled (state {})", what, to_string(state)));
}

}  // namespace semservo::hw
