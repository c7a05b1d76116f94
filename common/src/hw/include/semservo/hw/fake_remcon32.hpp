#pragma once
/// A fake Zeiss SEM speaking RemCon32 on a pseudo-terminal, acting on a hw::ColumnPlant (the
/// simulated World through sim::WorldColumnPlant, or InMemoryColumnPlant in tests). Replies as
/// the protocol does: `@` at once, then `>value` or `*code` after a short delay; the EHT ramps,
/// EDX is slow. Fault modes for tests: silence, garbage (PtyFakeDevice), error codes and `#` on
/// demand per command, stalls, dropped, duplicated and garbled lines, Point Electronic mode.
#include <chrono>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "semservo/hw/column.hpp"
#include "semservo/hw/pty_fake_device.hpp"

namespace semservo::hw {

/// The column's parameters in a map, with a plausible SEM's values to start from; values with
/// a hw::scan_param_specs() entry are validated as the World validates them. Thread safety: all
/// methods lock.
class InMemoryColumnPlant final : public ColumnPlant {
 public:
  InMemoryColumnPlant();
  core::Result<double> get(std::string_view name) const override;
  core::Status set(std::string_view name, double value) override;
  /// Every (name, value) ever set, in order.
  std::vector<std::pair<std::string, double>> history() const;

 private:
  mutable std::mutex mu_;
  std::map<std::string, double, std::less<>> values_;
  std::vector<std::pair<std::string, double>> history_;
};

class FakeRemcon32 final : public PtyFakeDevice {
 public:
  struct Options {
    bool point_electronic = false;  ///< CR-only line ends, no BBL? (Point Electronic's emulation)
    std::chrono::milliseconds reply_delay{50};  ///< between `@` and the result line
    double eht_ramp_kv_per_s = 10.0;            ///< EHT? lags an EHT set at this rate
    std::chrono::milliseconds edx_delay{1000};  ///< switching external scan takes this long
    std::vector<double> aperture_um = {30, 50, 70, 100};  ///< by APER index 1..n
    std::string version = "SmartSEM V06.00 (semservo fake)";
  };
  /// What happens to the reply lines of the next command(s), then the fault clears itself.
  enum class LineFault { none, drop_ack, drop_result, duplicate_result, garble_result };

  explicit FakeRemcon32(std::shared_ptr<ColumnPlant> plant);
  FakeRemcon32(std::shared_ptr<ColumnPlant> plant, Options options);
  ~FakeRemcon32() override;

  /// Answers `code` (600-617) to every `cmd` (the command word, e.g. "MAG"), or `#` when code is
  /// 0; a negative code clears it.
  void set_error(const std::string& cmd, int code);
  void clear_errors();
  /// Delays the result line of the next `count` commands by `stall` (the `@` still comes at once).
  void stall_next(std::chrono::milliseconds stall, int count = 1);
  void fault_next(LineFault fault, int count = 1);

  /// Keeps a symlink at `link` to the current pseudo-terminal, renewed by restart(), so a driver
  /// given the link finds the device again after it comes back.
  core::Status link_at(const std::string& link);
  /// Stops (the driver's line hangs up) and starts on a fresh pseudo-terminal, renewing the link.
  core::Status restart();
  /// Whether the fake currently sets the SEM's scan from its external inputs (EDX).
  bool external_scan() const;

 protected:
  std::optional<std::string> handle_request(const std::string& request) override;

 private:
  struct Reply {
    bool invalid = false;  ///< `#` alone
    std::string result;    ///< ">..." or "*NNN"
    std::chrono::milliseconds delay{0};
  };
  Reply execute(const std::string& word, const std::vector<std::string>& args);
  Reply set_plant(std::string_view name, double value);
  Reply read_plant(std::string_view name, double scale = 1.0);
  double eht_actual_kv() const;

  std::shared_ptr<ColumnPlant> plant_;
  Options options_;
  std::map<std::string, int> errors_;
  std::chrono::milliseconds stall_{0};
  int stall_count_ = 0;
  LineFault fault_ = LineFault::none;
  int fault_count_ = 0;
  // EHT ramp: from eht_from_kv_ at eht_t0_ towards the plant's beam_kv.
  double eht_from_kv_ = 0;
  std::chrono::steady_clock::time_point eht_t0_{};
  bool eht_ramping_ = false;
  double sro_wire_deg_ = 0;  ///< SRO as sent, 0..360; the plant gets it while SRON is 1
  bool scan_rotation_on_ = false;
  bool external_scan_ = false;
  std::string link_;
};

}  // namespace semservo::hw
