/// Fuzzes the NV 40/3 driver's reply parsing and its safety limits: a random sequence of driver
/// calls (connect, enable, moves in V and um, reads, closed-loop switches) against a serial line
/// whose replies, timeouts and hang-ups come from the input. Invariants: nothing crashes or hangs;
/// every `set` command the driver writes stays inside the configured limits, and two `set`
/// commands on one axis with no mode change in between differ by at most the step limit.
#include <fuzzer/FuzzedDataProvider.h>

#include <array>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>

#include "fuzz_common.hpp"
#include "fuzz_serial_line.hpp"
#include "semservo/hw/nv40_serial_stage.hpp"

namespace {
using namespace semservo;

struct Checker {
  hw::Nv40Config cfg;
  const fuzz::FuzzSerialLine* line = nullptr;
  std::array<std::optional<double>, 3> last{};  // last set value sent per axis since a mode change
  int pending_axis = -1;                        // the previous set command, if its write went out
  double pending_v = 0;

  void on_command(const std::string& c) {
    // on_command runs just before the write: the previous command's write result is known now.
    if (pending_axis >= 0 && line->last_write_ok)
      last[static_cast<std::size_t>(pending_axis)] = pending_v;
    pending_axis = -1;
    if (c.rfind("setk,", 0) == 0 || c.rfind(cfg.closed_loop_command + ",", 0) == 0) {
      last.fill(std::nullopt);
      return;
    }
    if (c.rfind("set,", 0) != 0) return;
    // set,<axis>,<value>
    const auto comma = c.find(',', 4);
    if (comma == std::string::npos) fuzz::fail("malformed set command: " + c);
    int axis = -1;
    std::from_chars(c.data() + 4, c.data() + comma, axis);
    if (axis < 0 || axis >= cfg.axis_count) fuzz::fail("set command on a missing axis: " + c);
    double v = 0;
    auto [p, ec] = std::from_chars(c.data() + comma + 1, c.data() + c.size(), v);
    if (ec != std::errc() || p != c.data() + c.size() || !std::isfinite(v))
      fuzz::fail("unparsable set value: " + c);
    const auto& lim = cfg.limits[static_cast<std::size_t>(axis)];
    // Open loop commands volts in [min_v, max_v]; closed loop micrometres in [0, range].
    const double range_um = (lim.max_v - lim.min_v) * cfg.um_per_v;
    const double lo = std::min(lim.min_v, 0.0), hi = std::max(lim.max_v, range_um);
    if (v < lo - 1e-9 || v > hi + 1e-9) fuzz::fail("set command outside the limits: " + c);
    const double step = std::max(lim.max_step_v, lim.max_step_v * cfg.um_per_v);
    const auto& prev = last[static_cast<std::size_t>(axis)];
    if (prev && std::abs(v - *prev) > step + 1e-6)
      fuzz::fail("set command exceeds the step limit: " + c);
    pending_axis = axis;
    pending_v = v;
  }
};
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  FuzzedDataProvider fdp(data, size);
  Checker chk;
  chk.cfg.reply_timeout = std::chrono::milliseconds(50);
  chk.cfg.check_errors_after_set = fdp.ConsumeBool();
  chk.cfg.axis_count = fdp.ConsumeIntegralInRange<int>(1, 3);
  auto line = std::make_unique<fuzz::FuzzSerialLine>(fdp);
  chk.line = line.get();
  hw::Nv40SerialStage stage(std::move(line), chk.cfg);
  stage.on_command = [&](const std::string& c) { chk.on_command(c); };
  for (int op = 0; op < 64 && fdp.remaining_bytes() > 0; ++op) {
    const int axis = fdp.ConsumeIntegralInRange<int>(-1, 3);
    switch (fdp.ConsumeIntegralInRange<int>(0, 10)) {
      case 0:
        (void)stage.connect();
        break;
      case 1:
        (void)stage.enable();
        break;
      case 2:
        (void)stage.disable();
        break;
      case 3:
        stage.disconnect();
        break;
      case 4:
        (void)stage.set_voltage_v(axis, fdp.ConsumeFloatingPoint<double>());
        break;
      case 5:
        (void)stage.move_to_um(axis, fdp.ConsumeFloatingPoint<double>());
        break;
      case 6:
        (void)stage.position_um(axis);
        break;
      case 7:
        (void)stage.voltage_v(axis);
        break;
      case 8:
        (void)stage.measure_v();
        break;
      case 9:
        (void)stage.set_closed_loop(axis, fdp.ConsumeBool());
        break;
      case 10:
        (void)stage.move_to_um(axis, fdp.ConsumeFloatingPointInRange<double>(-10, 110));
        break;
    }
  }
  return 0;
}
