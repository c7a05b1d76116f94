#pragma once
/// The life cycle every real driver shares (connect -> enable -> disable -> disconnect, see
/// device.hpp), written once. A driver derives from DeviceDriver<Role> and supplies only its
/// protocol steps: open and close its link, the handshake that proves the device answers, and
/// what enabling arms. The state machine, its refusals and the "<device>: <what>" form of every
/// error live here.
#include <functional>
#include <memory>
#include <string>
#include <string_view>
#include <utility>

#include "semservo/core/error.hpp"
#include "semservo/hw/device.hpp"
#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

/// "<device>: <what>", the form of every driver error ("NV40/3 on /dev/ttyUSB0: ...").
core::Error device_error(const std::string& device, core::Errc code, std::string_view what);
/// "<what> refused: not connected".
core::Error not_connected_error(const std::string& device, std::string_view what);
/// "<what> refused: motion is not enabled (state <state>)".
core::Error not_enabled_error(const std::string& device, std::string_view what, DeviceState state);

/// Role is the device role the driver implements (PiezoStage, Manipulator, Gripper).
/// A driver's destructor calls disconnect(): the base's cannot, its close_link() is gone by then.
/// Thread safety: none; one owner drives a device.
template <class Role>
class DeviceDriver : public Role {
 public:
  /// Opens the link and runs the handshake; a failed handshake closes the link again.
  /// Connecting a connected device does nothing.
  core::Status connect() final {
    if (state_ != DeviceState::disconnected) return {};
    if (auto st = open_link(); st) return st;
    if (auto st = handshake(); st) {
      close_link();
      return st;
    }
    state_ = DeviceState::connected;
    return {};
  }
  /// Arms the device and allows motion; refused unless connected. A failed arm() leaves the
  /// device connected.
  core::Status enable() final {
    if (state_ == DeviceState::enabled) return {};
    if (state_ != DeviceState::connected)
      return error(core::Errc::failed_precondition, "enable refused: not connected");
    if (auto st = arm(); st) return st;
    state_ = DeviceState::enabled;
    return {};
  }
  /// Refuses further motion and sends nothing: the device holds its last output.
  core::Status disable() final {
    if (state_ == DeviceState::enabled) state_ = DeviceState::connected;
    return {};
  }
  void disconnect() final {
    if (state_ == DeviceState::disconnected) return;
    close_link();
    state_ = DeviceState::disconnected;
  }
  DeviceState state() const final { return state_; }

 protected:
  /// Opens the link; the error it returns already names the device.
  virtual core::Status open_link() = 0;
  virtual void close_link() = 0;
  /// Checks, right after the link opened, that the right device answers.
  virtual core::Status handshake() = 0;
  /// What enabling does before motion is allowed.
  virtual core::Status arm() { return {}; }

  core::Error error(core::Errc code, std::string_view what) const {
    return device_error(this->name(), code, what);
  }
  /// Empty unless disconnected; `what` names the refused operation.
  core::Status require_connected(std::string_view what) const {
    if (state_ == DeviceState::disconnected) return not_connected_error(this->name(), what);
    return {};
  }
  /// Empty only while enabled; `what` names the refused operation.
  core::Status require_enabled(std::string_view what) const {
    if (state_ != DeviceState::enabled) return not_enabled_error(this->name(), what, state_);
    return {};
  }

 private:
  DeviceState state_ = DeviceState::disconnected;
};

/// A DeviceDriver over a SerialLine (the NV 40/3, the MM3A): the link is the line, and every
/// command the driver writes goes past on_command first.
template <class Role>
class SerialDeviceDriver : public DeviceDriver<Role> {
 public:
  /// Called with every command just before it is written (logging, property tests).
  std::function<void(const std::string&)> on_command;

 protected:
  explicit SerialDeviceDriver(std::unique_ptr<SerialLine> line) : line_(std::move(line)) {}

  core::Status open_link() override {
    if (auto st = line_->open(); st) return this->error(core::Errc::unavailable, st.message());
    return {};
  }
  void close_link() override { line_->close(); }

  std::unique_ptr<SerialLine> line_;
};

}  // namespace semservo::hw
