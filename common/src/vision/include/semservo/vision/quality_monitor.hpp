#pragma once
/// Live image-quality monitor and gate (thesis section 3.3.4): the SNR of every frame and the
/// structure of its noise (white part, line noise, correlation along the scan, scan-line
/// jitter), a robust fit of the SNR time series that finds the settling time after the filament
/// is switched on, and a yes/no gate with a reason, so that autofocus, drift and servo loops can
/// refuse to act on pure noise or on frames whose line jitter would bias registration.
/// Pure: no I/O, no threads, no clocks (times come from the frames).
#include <cstdint>
#include <deque>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "semservo/core/frame.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::vision {

/// One point of the SNR time series, with the noise structure the estimator saw (the fields of
/// SnrEstimate of the same name; 0 for estimators that do not measure it).
struct SnrSample {
  double t_s = 0;  ///< acquisition time (s, the frames' clock)
  double snr_db = 0;
  std::uint64_t sequence = 0;
  double white_noise_std = 0;      ///< grey levels
  double line_noise_fraction = 0;  ///< 0..1 of the noise variance
  double scan_correlation = 0;     ///< lag-1 along x
  double jitter_px = 0;            ///< RMS line-start jitter (px)
};

/// An SNR estimate's numbers by the names of its fields, in this order: snr_db, noise_std,
/// signal_std, white_noise_std, line_noise_fraction, scan_correlation, jitter_px; what progress
/// metrics and JSON reports print.
std::vector<std::pair<std::string, double>> snr_fields(const SnrEstimate& e);

/// Options of the settling detector.
struct SettlingOptions {
  int smoothing_window = 9;        ///< running-median length (samples, odd) against spikes
  double tail_fraction = 0.25;     ///< share of the series that defines the stable level
  double tolerance_db = 0.5;       ///< settled = the smoothed SNR stays this close to the level
  double max_tail_drift_db = 0.5;  ///< the tail's fitted trend may change this much at most
  int min_samples = 12;            ///< fewer samples: no verdict
};

/// What the robust fit found. Times are seconds since the reference (filament switch-on).
struct SettlingResult {
  bool settled = false;
  double settling_time_s = 0;      ///< first time after which the SNR stays in the band
  double stable_snr_db = 0;        ///< median SNR of the tail
  double tail_slope_db_per_s = 0;  ///< Theil-Sen slope of the tail (0 when settled and flat)
  double residual_std_db = 0;      ///< robust spread of the samples around the fit
  std::vector<double> fitted_db;   ///< smoothed series, one value per sample
  std::string reason;              ///< why not settled, or a one-line summary
};

/// Robust settling-time detection on a time series (sorted by time). `t0_s` is the time of
/// filament switch-on; nullopt = the first sample's time.
SettlingResult detect_settling(const std::vector<SnrSample>& series, const SettlingOptions& options,
                               std::optional<double> t0_s = std::nullopt);

/// Quality of one frame. `snr` carries the noise structure too (white_noise_std,
/// line_noise_fraction, scan_correlation, jitter_px).
struct FrameQuality {
  std::uint64_t sequence = 0;
  double t_s = 0;
  SnrEstimate snr;
  double normalized_variance = 0;  ///< sharpness (thesis eq. 4.11) of the same region
};

/// Verdict of the gate.
struct GateDecision {
  bool ok = false;
  std::string reason;  ///< e.g. "SNR 9.8 dB below the 12 dB floor"
  double snr_db = 0;
  double jitter_px = 0;  ///< the frame's scan-line jitter (SnrEstimate::jitter_px)
};

struct QualityGateConfig {
  double min_snr_db = 12.0;                       ///< the floor
  std::optional<double> max_age_s;                ///< refuse frames older than this (needs `now_s`)
  bool require_settled = false;                   ///< refuse until the filament has settled
  std::optional<double> min_normalized_variance;  ///< optional sharpness floor
  /// Refuse frames whose RMS scan-line jitter (SnrEstimate::jitter_px) is above this: the line
  /// starts scatter along x, which blurs and shifts what registration sees. Unset: no limit.
  std::optional<double> max_jitter_px;
};

/// Throws std::invalid_argument unless `max_jitter_px` is unset or a finite number >= 0
/// (the message names the value).
void check_max_jitter_px(std::optional<double> max_jitter_px);

/// Why a frame with this noise estimate fails the jitter limit, e.g. "scan-line jitter 0.42 px
/// RMS above the 0.3 px limit"; empty when it passes or there is no limit. A jitter that is not
/// a number fails.
std::string jitter_refusal(const SnrEstimate& e, std::optional<double> max_jitter_px);

struct QualityMonitorConfig {
  SnrOptions snr;  ///< estimator and ROI used for every frame
  QualityGateConfig gate;
  SettlingOptions settling;
  std::size_t history_capacity = 20000;  ///< oldest samples are dropped beyond this
};

/// Pure gate function: decides on one frame's quality. `settling` is consulted only when the
/// config requires it; `now_s` only when max_age_s is set. Throws std::invalid_argument for an
/// impossible max_jitter_px (check_max_jitter_px).
GateDecision evaluate_gate(const FrameQuality& q, const QualityGateConfig& config,
                           const SettlingResult* settling = nullptr,
                           std::optional<double> now_s = std::nullopt);

/// Accumulates frame qualities and answers gate queries. Thread safety: none; the owning task
/// serialises access (it is cheap: each frame costs one SNR estimate).
class QualityMonitor {
 public:
  /// Throws std::invalid_argument for a history_capacity of 0 or an impossible max_jitter_px.
  explicit QualityMonitor(QualityMonitorConfig config = {});

  /// Estimates the SNR (and normalised variance) of a frame and appends it to the series.
  /// Throws std::invalid_argument if the frame's image is unusable (empty, wrong type, ROI).
  const FrameQuality& add_frame(const core::Frame& frame);
  /// Appends a precomputed quality (e.g. replayed from a log).
  const FrameQuality& add(const FrameQuality& q);
  /// Time of filament switch-on (s, frames' clock); default: the first frame's time.
  void mark_filament_on(double t_s);
  void reset();

  const std::deque<FrameQuality>& history() const { return history_; }
  std::optional<FrameQuality> latest() const;
  std::vector<SnrSample> series() const;
  /// Robust fit of the whole series (recomputed on demand).
  SettlingResult settling() const;
  /// Gate on the latest frame.
  GateDecision gate(std::optional<double> now_s = std::nullopt) const;
  const QualityMonitorConfig& config() const { return config_; }

 private:
  QualityMonitorConfig config_;
  std::deque<FrameQuality> history_;
  std::optional<double> t0_s_;
};

}  // namespace semservo::vision
