#pragma once
// A stand-in for comedilib linked into a test program in place of the real library (the
// program's own definitions of comedi_open, comedi_command, ... take precedence over
// libcomedi.so's), so hw::ComediDaq's device code runs without a board. The "board" is an NI
// 6251-like model: its command_test rounds periods to its tick and adjusts the conversion time,
// and once triggered a worker thread reads the AO samples written to the comedi file (a socket
// pair stands for it) and answers each with ai_per_ao AI scans that loop AO back (AI channel c
// = AO channel c % n_ao, in volts), like a wire from AO0/AO1 to AI0/AI1. Nothing here talks to a
// kernel driver.
#include <comedilib.h>

#include <mutex>
#include <set>
#include <string>
#include <vector>

namespace semservo::test {

struct FakeComediSubdevice {
  int n_channels = 0;
  lsampl_t maxdata = 65535;
  int flags = 0;
  std::vector<comedi_range> ranges;
  int buffer_bytes = 16384;
};

struct FakeComedi {
  std::string path = "/dev/comedi-fake";
  std::string denied_path = "/dev/comedi-denied";  ///< opens with EACCES
  std::string driver = "ni_pcimio", board = "pci-6251";
  FakeComediSubdevice ai{16,
                         65535,
                         SDF_LSAMPL | SDF_CMD_READ,
                         {{-10, 10, UNIT_volt}, {-5, 5, UNIT_volt}, {0, 20, UNIT_mA}}};
  FakeComediSubdevice ao{2, 65535, SDF_CMD_WRITE, {{-10, 10, UNIT_volt}, {-5, 5, UNIT_volt}}};
  unsigned quantum_ns = 50;
  unsigned ai_min_ns(unsigned n) const { return n == 1 ? 800 : 1000 * n; }
  unsigned ao_min_ns(unsigned n) const { return n == 1 ? 350 : 500; }
  unsigned ai_convert_min_ns = 200;
  unsigned ao_max_ns = 50u << 24;
  unsigned max_scans = 1u << 24;
  std::set<unsigned> ao_trignums{0, 18};  ///< AO internal trigger numbers the "kernel" takes
  bool stuck = false;                     ///< once triggered, produce no AI samples

  // What the driver did, in order: "command ai", "trigger ao 18", "data_write 1 0 1 0 39321"...
  std::vector<std::string> log;
  std::mutex log_mu;
  void record(std::string s) {
    std::lock_guard lock(log_mu);
    log.push_back(std::move(s));
  }
  std::vector<std::string> events() {
    std::lock_guard lock(log_mu);
    return log;
  }
};

/// The one fake board; tests reset it with `reset_fake_comedi()` before each case.
FakeComedi& fake_comedi();
void reset_fake_comedi();

}  // namespace semservo::test
