#pragma once
/// The SEM column over Zeiss RemCon32 (the SmartSEM remote-control line protocol, RS-232 9600
/// 8N1 directly or through a serial-to-TCP bridge), or Point Electronic's emulation of it.
/// Parameters, wire commands and units: docs/instruments.md, "Column: Zeiss RemCon32".
#include <chrono>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "semservo/hw/column.hpp"
#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

struct RemconOptions {
  /// Line end sent after each command; the manual asks for CR with LF optional, Point
  /// Electronic's emulation wants CR alone.
  std::string eol = "\r\n";
  /// Whether BBL? exists (Point Electronic's emulation lacks it: blanking is then shadowed).
  bool blank_query = true;
  /// "RemCon32" in names and errors.
  std::string label = "RemCon32";
  std::chrono::milliseconds write_timeout{1000};
  std::chrono::milliseconds ack_timeout{1000};      ///< for the `@`/`#` line
  std::chrono::milliseconds result_timeout{10000};  ///< for the `>`/`*` line (replies of 3 s seen)
  /// EHT set: EHT? reads the actual value, which ramps; poll until it is within the tolerance.
  double eht_tolerance_kv = 0.05;
  std::chrono::milliseconds eht_poll_interval{200};
  std::chrono::milliseconds eht_settle_timeout{60000};
  /// Objective aperture diameters by RemCon index (APER 1 is the first entry).
  std::vector<double> aperture_um = {30, 50, 70, 100};

  /// The options for Point Electronic's RemCon emulation (CR only, no BBL?).
  static RemconOptions point_electronic();
};

/// RemCon32's own parameters that hw::scan_param_specs() does not have: "blanked" (BBLK/BBL?,
/// 0 or 1) and "external_scan" (EDX/EXS?, 0 or 1: the SEM takes its scan from the external
/// X/Y inputs).
inline constexpr std::string_view kBlankedParam = "blanked";
inline constexpr std::string_view kExternalScanParam = "external_scan";

/// hw::Column over RemCon32. Every exchange discards stale input first; after a timeout or a
/// garbled reply the next exchange resynchronises (VER? until its SmartSEM reply) so a late
/// reply never pairs with a later command. A line that hangs up is reopened and the handshake
/// redone, once per call. Thread safety: none (one owner, as hw::Column).
class RemconColumn final : public Column {
 public:
  explicit RemconColumn(std::unique_ptr<SerialLine> line, RemconOptions options = {});
  ~RemconColumn() override;

  std::string name() const override;
  core::Status connect() override;
  void disconnect() override;
  bool connected() const override { return connected_; }
  std::vector<std::string> params() const override;
  core::Result<double> get(std::string_view name) override;
  core::Status set(std::string_view name, double value) override;

  /// The VER? reply of the last handshake (e.g. "SmartSEM V05.06").
  const std::string& version() const { return version_; }
  /// Sends one raw command and returns its `>` value text (empty for setters); errors as get().
  core::Result<std::string> command(const std::string& cmd, std::string_view what = {});

 private:
  core::Result<std::string> exchange_once(const std::string& cmd, std::string_view what);
  core::Result<std::string> read_result(const std::string& cmd, std::string_view what);
  /// The next non-blank line before `deadline`; nullopt on timeout, an error on hang-up.
  core::Result<std::optional<std::string>> next_line(
      std::chrono::steady_clock::time_point deadline);
  core::Status handshake();
  /// VER? until a SmartSEM reply; strict: the first value line must be it (a fresh line).
  core::Status resync(bool strict);
  core::Status reconnect(const core::Error& why);
  core::Result<std::vector<double>> query(const std::string& cmd, std::string_view what,
                                          std::size_t count);
  core::Status set_eht(double kv);
  core::Status set_stigmator(std::string_view name, double value);
  core::Status check_value(std::string_view name, double value) const;
  core::Error error(core::Errc code, const std::string& what) const;
  std::string described(const std::string& cmd, std::string_view what) const;

  std::unique_ptr<SerialLine> line_;
  RemconOptions options_;
  bool wanted_ = false;  ///< connect() called and no disconnect() since: calls reconnect
  bool connected_ = false;
  bool need_resync_ = false;
  std::string version_;
  std::optional<double> blanked_shadow_;  ///< without BBL?, the last blanking set
};

/// A column from a spec: "remcon:/dev/ttyS0" (serial 9600 8N1, no flow control) or
/// "remcon-tcp:HOST:PORT" (serial-to-TCP bridge). Not connected yet; invalid_argument names a
/// malformed spec.
core::Result<std::unique_ptr<RemconColumn>> make_remcon_column(std::string_view spec,
                                                               RemconOptions options = {});

}  // namespace semservo::hw
