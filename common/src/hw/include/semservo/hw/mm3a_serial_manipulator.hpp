#pragma once
/// Driver for the Kleindiek MM3A micromanipulator controller over a serial line (19200 8N1,
/// ASCII commands ending in ';', e.g. `coarse A +100;`, `counterread;`).
///
/// Protocol assumptions (no official document was available; command names follow the RELACS
/// kleindiek plug-in): motion and setting commands are silent; `counterread;` answers one line
/// `A <n> B <n> C <n>` ending in CR LF; `version;` answers one line; a rejected command answers
/// `error: <text>`. The driver verifies every move by reading the counters back.
#include <array>
#include <chrono>
#include <functional>
#include <memory>
#include <string>

#include "semservo/hw/device_driver.hpp"
#include "semservo/hw/manipulator.hpp"
#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

struct Mm3aConfig {
  long max_steps_per_command = 5000;
  std::chrono::milliseconds reply_timeout{200};
  int read_retries = 2;
  bool verify_moves = true;  ///< read the counters after each move and compare
};

/// Serial settings the MM3A controller uses.
SerialConfig mm3a_serial_config();

/// Connecting asks `version;` and expects "MM3A" in the answer; enabling reads the counters.
/// Thread safety: none; one owner drives the manipulator.
class Mm3aSerialManipulator final : public SerialDeviceDriver<Manipulator> {
 public:
  Mm3aSerialManipulator(std::unique_ptr<SerialLine> line, Mm3aConfig config = {});
  ~Mm3aSerialManipulator() override;

  std::string name() const override;

  int axis_count() const override { return 3; }
  core::Result<long> move_steps(int axis, long steps) override;
  core::Result<std::array<long, 3>> counters() override;
  core::Status reset_counters() override;
  core::Status set_amplitude(int axis, int amplitude) override;

 private:
  core::Status handshake() override;
  core::Status arm() override;

  core::Status send(const std::string& command);
  core::Result<std::string> query(const std::string& command, bool retry);

  Mm3aConfig config_;
  std::array<long, 3> counters_{};
};

}  // namespace semservo::hw
