#pragma once
/// The external-scan backend's scan controller: semservo is the scan generator. A DAQ
/// (hw::StreamingDaq) writes the X/Y deflection waveform the scan plan builds (scan::ScanPlan)
/// and samples the detector, the reducer turns the samples into pixels (scan::PixelReducer), and
/// the column (hw::Column, e.g. Zeiss RemCon32) sets what the lenses and the gun own.
#include <array>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <string_view>

#include "semservo/core/focus_curve.hpp"
#include "semservo/hw/column.hpp"
#include "semservo/hw/scan_controller.hpp"
#include "semservo/hw/streaming_daq.hpp"
#include "semservo/scan/scan_plan.hpp"

namespace semservo::image_server {

/// How the external scan is wired and timed ([external_scan] in the TOML, docs/instruments.md).
struct ExternalScanOptions {
  hw::DaqStreamConfig stream;             ///< AO (x, y) and AI (SE first) channels and their ranges
  std::array<scan::SafeRange, 2> safe{};  ///< the scan inputs' safe range, x and y
  scan::FieldCalibration field = scan::FieldCalibration::uniform({});
  /// Field width at magnification 1 (um): the field at magnification m is this / m wide.
  double field_width_um_at_mag1 = 212.3 * 512;
  double settle_ns = 0;        ///< line settle (flyback), dropped
  double frame_settle_ns = 0;  ///< before each frame, dropped
  bool settle_run_up = false;  ///< the settle runs up to the line start (scan::ScanSettings)
  int oversampling = 1;        ///< detector samples per pixel
  bool serpentine = false;
  /// Detector video range (volts) mapped to the grey scale; equal ends: the AI range.
  double video_min_v = 0, video_max_v = 0;
  double focus_curve_z0_mm = 10;  ///< focus_step <-> wd_mm when the column sets only wd_mm
  /// Added to each DAQ wait beyond the time the samples take to play.
  std::chrono::milliseconds io_timeout{2000};
  /// The acquisition clock of frame headers (ns); default: std::chrono::steady_clock.
  std::function<std::int64_t()> now_ns;
  /// The commanded stage position at scan start, when the server knows it (simulator).
  std::function<core::StagePositionUm()> stage_um;
  /// Called with every scan-generator setting that took effect (the simulator's World mirrors
  /// the geometry so its truth speaks of the scanned field).
  std::function<void(std::string_view, double)> on_scan_setting;
};

/// Routes each semservo parameter to the column (what Column::params() lists) or to the scan
/// generator; refuses, naming the backend, what neither does. Thread safety: get/set from one
/// thread while another acquires; interrupt() from any thread.
class ExternalScanController final : public hw::ScanController {
 public:
  /// `column` may be null (--column none): then the magnification is a setting semservo only
  /// records (set it to what the microscope's panel shows) and the lens parameters are refused.
  ExternalScanController(std::unique_ptr<hw::StreamingDaq> daq, std::unique_ptr<hw::Column> column,
                         ExternalScanOptions opts);
  ~ExternalScanController() override;

  /// Opens the DAQ and reads its capabilities; the error names the device.
  core::Status open_daq();
  /// Connects the column and reads every value it owns; the error names the column. Until it
  /// succeeds, acquire() retries it (once a second) and fails with its reason.
  core::Status connect_column();

  std::string name() const override;
  core::Result<double> get(std::string_view name) const override;
  core::Status set(std::string_view name, double value) override;
  /// Plays one frame through the DAQ and reduces it; parks the beam after the frame.
  core::Result<core::FramePtr> acquire() override;
  std::uint64_t settings_generation() const override;
  std::uint64_t next_sequence() const override;
  /// Wakes an acquire() in progress (it stops the stream, parks and returns cancelled), and
  /// every later acquire() returns cancelled: shutdown.
  void interrupt();

  /// Where a parameter goes (for messages and docs).
  enum class Route { generator, column, focus_curve, none };
  Route route(std::string_view name) const;

 private:
  struct Snapshot;
  core::Status set_generator(std::string_view name, double value);
  core::Status set_column(std::string_view name, double value);
  core::Status check_plan(const scan::ScanSettings& s, double magnification) const;
  double magnification_locked() const;
  scan::ScanSettings settings_locked(double magnification) const;
  Snapshot snapshot();
  core::Result<cv::Mat> scan_frame(const scan::ScanPlan& plan);
  core::Status play(const scan::ScanPlan& plan, scan::PixelReducer& reducer);
  core::Status reopen_daq_if_needed();
  core::Status column_ready();
  scan::DaqTiming timing() const;
  core::Error refused(std::string_view name) const;
  core::Error daq_error(const core::Error& e) const;
  std::int64_t now_ns() const;
  double field_width_um(double magnification) const;

  std::unique_ptr<hw::StreamingDaq> daq_;
  std::unique_ptr<hw::Column> column_;
  ExternalScanOptions o_;
  core::FocusCurve curve_;
  std::set<std::string, std::less<>> column_params_;

  mutable std::mutex mu_;                             // the settings below
  mutable std::mutex column_mu_;                      // the column link (one owner at a time)
  std::map<std::string, double, std::less<>> local_;  // generator settings
  std::map<std::string, double, std::less<>> column_cache_;  // last values set or read
  double focus_step_ = 0;
  std::uint64_t generation_ = 0, sequence_ = 0;
  bool daq_failed_ = false;
  bool column_ready_ = false;
  std::chrono::steady_clock::time_point last_connect_attempt_{};
  std::string last_column_error_;
  std::atomic<bool> interrupted_{false};
};

}  // namespace semservo::image_server
