#pragma once
/// Driver for the piezosystem jena NV 40/3 three-channel piezo amplifier over a serial line
/// (19200 8N1, XON/XOFF, CR-terminated ASCII). Every voltage it sends is clamped to the
/// configured limits and no command moves an output by more than max_step_v; reads are retried
/// on timeout, moves never are. Errors name the device path and the exchange that failed.
#include <array>
#include <chrono>
#include <functional>
#include <memory>
#include <string>

#include "semservo/hw/device_driver.hpp"
#include "semservo/hw/serial_line.hpp"
#include "semservo/hw/stage.hpp"

namespace semservo::hw {

/// The NV 40/3's output range, the outer bound of every installation limit ([devices] stage_*);
/// its max_step_v is the driver's default step bound, the largest an installation may set.
inline constexpr VoltageLimits kNv40OutputRange{-20.0, 130.0, 10.0};
/// TRITOR 100 travel over that range (100 um over 150 V); micrometres count from its low end.
inline constexpr double kNv40UmPerV = 100.0 / 150.0;

struct Nv40Config {
  int axis_count = 3;
  /// This installation's limits per axis: every command is clamped to them. The constructor
  /// clamps each range into `hardware`, so no configuration can widen it past the amplifier.
  std::array<VoltageLimits, 3> limits{};
  /// The amplifier's own range; open-loop micrometres count from hardware.min_v, whatever the
  /// installation limits, so narrowing them does not move the micrometre frame.
  VoltageLimits hardware = kNv40OutputRange;
  std::chrono::milliseconds reply_timeout{200};
  int read_retries = 2;  ///< extra attempts for rk/measure/ERR? after a timeout
  /// Open-loop micrometre methods: position_um = (V - hardware.min_v) * um_per_v (TRITOR 100:
  /// 100 um over 150 V). Hysteresis compensation belongs to the control layer, not here.
  double um_per_v = kNv40UmPerV;
  bool check_errors_after_set = true;  ///< send ERR? after each set command
  /// The closed-loop switch: "chloop" (EPICS NV40 driver) or "cloop" (another source).
  std::string closed_loop_command = "chloop";
};

/// Connecting sends ERR? (which also clears a stale latched error); enabling switches every
/// axis to remote control and checks its reading is inside the limits. Disabling leaves remote
/// control on: switching it off would hand the output to the front-panel knob, which can make
/// the platform jump.
/// Thread safety: none; one owner drives the amplifier.
class Nv40SerialStage final : public SerialDeviceDriver<PiezoStage> {
 public:
  Nv40SerialStage(std::unique_ptr<SerialLine> line, Nv40Config config = {});
  ~Nv40SerialStage() override;

  std::string name() const override;

  int axis_count() const override { return config_.axis_count; }
  core::Result<double> move_to_um(int axis, double position_um) override;
  core::Result<double> position_um(int axis) override;
  RangeUm limits_um(int axis) const override;

  core::Result<double> set_voltage_v(int axis, double voltage_v) override;
  core::Result<double> voltage_v(int axis) override;
  core::Result<std::array<double, 3>> measure_v() override;
  VoltageLimits limits_v(int axis) const override;
  VoltageLimits hardware_limits_v(int axis) const override { return config_.hardware; }
  core::Status set_closed_loop(int axis, bool on) override;

  /// Last value commanded on an axis (V in open loop, um in closed loop).
  double last_commanded(int axis) const {
    return last_milli_[static_cast<std::size_t>(axis)] / 1000.0;
  }

 private:
  core::Status handshake() override;
  core::Status arm() override;

  core::Status check_axis(int axis) const;
  core::Status send(const std::string& command);
  core::Result<std::string> query(const std::string& command, bool retry);
  core::Status check_device_error(const std::string& after);
  core::Result<double> read_channel(int axis);
  core::Result<double> command_milli(int axis, long target_milli, long min_milli, long max_milli,
                                     long step_milli);

  Nv40Config config_;
  std::array<long, 3> last_milli_{};  ///< last commanded value in mV (open) or nm (closed)
  std::array<bool, 3> closed_{};
};

}  // namespace semservo::hw
