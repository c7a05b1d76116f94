#pragma once
/// Life cycle shared by every device role: connect -> enable -> disable -> disconnect.
/// Connecting opens the link and checks the device answers; only enabling allows motion.
#include <string>
#include <string_view>

#include "semservo/core/error.hpp"

namespace semservo::hw {

enum class DeviceState { disconnected, connected, enabled };

std::string_view to_string(DeviceState s) noexcept;

/// A device role's life cycle. Thread safety: none; one owner drives a device.
class Device {
 public:
  virtual ~Device() = default;
  /// Human-readable identity used in every error message, e.g. "NV40/3 on /dev/ttyUSB0".
  virtual std::string name() const = 0;
  /// Opens the link and checks the device answers. Motion stays refused.
  virtual core::Status connect() = 0;
  /// Allows motion (e.g. switches the amplifier to remote control). Requires connected.
  virtual core::Status enable() = 0;
  /// Refuses further motion; the device holds its last output.
  virtual core::Status disable() = 0;
  /// Closes the link. Always succeeds from any state.
  virtual void disconnect() = 0;
  virtual DeviceState state() const = 0;
};

}  // namespace semservo::hw
