/// Fuzzes the MM3A driver's reply parsing (version, `A <n> B <n> C <n>` counters, `error:`
/// lines) with a random sequence of driver calls against a serial line whose replies, timeouts
/// and hang-ups come from the input. Invariants: nothing crashes or hangs; every `coarse`
/// command stays within max_steps_per_command and is well formed; amplitudes stay in 1..80.
#include <fuzzer/FuzzedDataProvider.h>

#include <charconv>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <string>

#include "fuzz_common.hpp"
#include "fuzz_serial_line.hpp"
#include "semservo/hw/mm3a_serial_manipulator.hpp"

namespace {
using namespace semservo;

void check_command(const std::string& c, long max_steps) {
  if (c.empty() || c.back() != ';') fuzz::fail("command without ';': " + c);
  auto number_after = [&](std::size_t pos) {
    long v = 0;
    const char* b = c.data() + pos;
    if (*b == '+') ++b;
    auto [p, ec] = std::from_chars(b, c.data() + c.size() - 1, v);
    if (ec != std::errc() || p != c.data() + c.size() - 1) fuzz::fail("malformed command: " + c);
    return v;
  };
  if (c.rfind("coarse ", 0) == 0) {
    if (c.size() < 11 || (c[7] != 'A' && c[7] != 'B' && c[7] != 'C') || c[8] != ' ')
      fuzz::fail("malformed coarse command: " + c);
    const long n = number_after(9);
    if (n == 0 || std::labs(n) > max_steps) fuzz::fail("coarse step count out of range: " + c);
  } else if (c.rfind("amplitudepos ", 0) == 0 || c.rfind("amplitudeneg ", 0) == 0) {
    const long a = number_after(15);
    if (a < 1 || a > 80) fuzz::fail("amplitude out of range: " + c);
  }
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  FuzzedDataProvider fdp(data, size);
  hw::Mm3aConfig cfg;
  cfg.reply_timeout = std::chrono::milliseconds(50);
  cfg.verify_moves = fdp.ConsumeBool();
  hw::Mm3aSerialManipulator m(std::make_unique<fuzz::FuzzSerialLine>(fdp), cfg);
  m.on_command = [&](const std::string& c) { check_command(c, cfg.max_steps_per_command); };
  for (int op = 0; op < 64 && fdp.remaining_bytes() > 0; ++op) {
    const int axis = fdp.ConsumeIntegralInRange<int>(-1, 3);
    switch (fdp.ConsumeIntegralInRange<int>(0, 7)) {
      case 0:
        (void)m.connect();
        break;
      case 1:
        (void)m.enable();
        break;
      case 2:
        (void)m.disable();
        break;
      case 3:
        m.disconnect();
        break;
      case 4:
        (void)m.move_steps(axis, fdp.ConsumeIntegral<long>());
        break;
      case 5:
        (void)m.counters();
        break;
      case 6:
        (void)m.reset_counters();
        break;
      case 7:
        (void)m.set_amplitude(axis, fdp.ConsumeIntegral<int>());
        break;
    }
  }
  return 0;
}
