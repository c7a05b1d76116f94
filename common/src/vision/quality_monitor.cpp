// Quality monitor and gate: SNR time series, robust settling detection (thesis 3.3.4), gate.
#include "semservo/vision/quality_monitor.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>
#include <string>

#include "semservo/vision/sharpness.hpp"

namespace semservo::vision {
namespace {

double median_of(std::vector<double> v) {
  if (v.empty()) return 0;
  const auto mid = v.begin() + v.size() / 2;
  std::nth_element(v.begin(), mid, v.end());
  if (v.size() % 2 == 1) return *mid;
  const double hi = *mid;
  const double lo = *std::max_element(v.begin(), mid);
  return 0.5 * (lo + hi);
}

std::string fmt(const char* format, double a, double b = 0, double c = 0) {
  char buf[256];
  std::snprintf(buf, sizeof buf, format, a, b, c);
  return buf;
}

// Theil-Sen slope: median of pairwise slopes; at most ~200 points so it stays O(4e4).
double theil_sen_slope(const std::vector<double>& t, const std::vector<double>& y) {
  const std::size_t n = t.size();
  const std::size_t step = std::max<std::size_t>(1, n / 200);
  std::vector<double> slopes;
  for (std::size_t i = 0; i < n; i += step) {
    for (std::size_t j = i + step; j < n; j += step) {
      const double dt = t[j] - t[i];
      if (dt > 0) slopes.push_back((y[j] - y[i]) / dt);
    }
  }
  return median_of(std::move(slopes));
}

}  // namespace

std::vector<std::pair<std::string, double>> snr_fields(const SnrEstimate& e) {
  return {{"snr_db", e.snr_db},
          {"noise_std", e.noise_std},
          {"signal_std", e.signal_std},
          {"white_noise_std", e.white_noise_std},
          {"line_noise_fraction", e.line_noise_fraction},
          {"scan_correlation", e.scan_correlation},
          {"jitter_px", e.jitter_px}};
}

SettlingResult detect_settling(const std::vector<SnrSample>& series, const SettlingOptions& o,
                               std::optional<double> t0_s) {
  SettlingResult r;
  const std::size_t n = series.size();
  if (o.min_samples < 3 || o.tail_fraction <= 0 || o.tail_fraction >= 1 || o.tolerance_db <= 0) {
    throw std::invalid_argument(
        "settling: need min_samples >= 3, 0 < tail_fraction < 1 and tolerance_db > 0");
  }
  if (n < std::size_t(o.min_samples)) {
    r.reason =
        "only " + std::to_string(n) + " SNR samples (need " + std::to_string(o.min_samples) + ")";
    return r;
  }
  for (std::size_t i = 1; i < n; ++i) {
    if (!(series[i].t_s >= series[i - 1].t_s)) {
      throw std::invalid_argument("settling: samples must be sorted by time");
    }
  }
  const double t0 = t0_s.value_or(series.front().t_s);
  std::vector<double> t(n), y(n);
  for (std::size_t i = 0; i < n; ++i) {
    t[i] = series[i].t_s;
    y[i] = std::isfinite(series[i].snr_db) ? series[i].snr_db : kSnrFloorDb;
  }

  // Running median: spikes ("multiple peaks" in the thesis' raw data) do not move it.
  // The window grows with the series (5 % of it) so that a long record is smoothed enough.
  const int w_wanted = std::max(o.smoothing_window, int(n / 20)) | 1;
  const int w = std::max(1, std::min<int>(w_wanted, int(n) | 1));
  const int h = w / 2;
  r.fitted_db.resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    const std::size_t a = i >= std::size_t(h) ? i - h : 0;
    const std::size_t b = std::min(n, i + h + 1);
    r.fitted_db[i] = median_of(std::vector<double>(y.begin() + a, y.begin() + b));
  }
  std::vector<double> res(n);
  for (std::size_t i = 0; i < n; ++i) res[i] = std::abs(y[i] - r.fitted_db[i]);
  r.residual_std_db = 1.482602218505602 * median_of(res);

  const std::size_t tail_n = std::max<std::size_t>(3, std::size_t(std::ceil(o.tail_fraction * n)));
  const std::size_t tail_start = n - tail_n;
  const std::vector<double> tail_t(t.begin() + tail_start, t.end());
  const std::vector<double> tail_y(y.begin() + tail_start, y.end());
  r.stable_snr_db = median_of(tail_y);
  r.tail_slope_db_per_s = theil_sen_slope(tail_t, tail_y);
  const double tail_duration = tail_t.back() - tail_t.front();
  const double drift = r.tail_slope_db_per_s * tail_duration;

  // Band: the tolerance, widened if the smoothed series itself is noisier than that.
  const double fit_noise = 1.2533 * r.residual_std_db / std::sqrt(double(w));
  const double band = std::max(o.tolerance_db, 3 * fit_noise);
  // Last sample of the last out-of-band run that lasts at least half a window: shorter runs
  // are the smoother's own scatter near the band edge, not the filament.
  const std::size_t min_run = std::max<std::size_t>(1, std::size_t(h));
  std::size_t last_out = n;  // n = never out of band
  std::size_t run = 0;
  for (std::size_t i = 0; i < n; ++i) {
    const bool out = std::abs(r.fitted_db[i] - r.stable_snr_db) > band;
    run = out ? run + 1 : 0;
    if (out && (run >= min_run || i < min_run)) last_out = i;
  }
  const std::size_t settle_idx = last_out == n ? 0 : last_out + 1;
  r.settling_time_s = (settle_idx < n ? t[settle_idx] : t.back()) - t0;

  if (std::abs(drift) > o.max_tail_drift_db) {
    r.reason = fmt("SNR still changing: trend %+.2f dB over the last %.0f s", drift, tail_duration);
    return r;
  }
  if (settle_idx >= tail_start) {
    r.reason = fmt("SNR left the %.2f dB band around %.1f dB within the last %.0f s", band,
                   r.stable_snr_db, tail_duration);
    return r;
  }
  r.settled = true;
  r.reason = fmt("settled after %.0f s at %.1f dB", r.settling_time_s, r.stable_snr_db);
  return r;
}

void check_max_jitter_px(std::optional<double> max_jitter_px) {
  if (max_jitter_px && !(std::isfinite(*max_jitter_px) && *max_jitter_px >= 0)) {
    throw std::invalid_argument(
        fmt("quality gate: max_jitter_px must be a finite number of pixels >= 0, got %g",
            *max_jitter_px));
  }
}

std::string jitter_refusal(const SnrEstimate& e, std::optional<double> max_jitter_px) {
  if (!max_jitter_px || e.jitter_px <= *max_jitter_px) return {};
  return fmt("scan-line jitter %.2f px RMS above the %g px limit", e.jitter_px, *max_jitter_px);
}

GateDecision evaluate_gate(const FrameQuality& q, const QualityGateConfig& c,
                           const SettlingResult* settling, std::optional<double> now_s) {
  check_max_jitter_px(c.max_jitter_px);
  GateDecision d;
  d.snr_db = q.snr.snr_db;
  d.jitter_px = q.snr.jitter_px;
  if (!std::isfinite(q.snr.snr_db)) {
    d.reason = "SNR of frame " + std::to_string(q.sequence) + " is not a number";
    return d;
  }
  if (q.snr.snr_db < c.min_snr_db) {
    d.reason = fmt("SNR %.1f dB below the %g dB floor", q.snr.snr_db, c.min_snr_db);
    return d;
  }
  if (c.max_age_s && now_s && *now_s - q.t_s > *c.max_age_s) {
    d.reason = "frame " + std::to_string(q.sequence) +
               fmt(" is %.1f s old (limit %g s)", *now_s - q.t_s, *c.max_age_s);
    return d;
  }
  if (c.min_normalized_variance && q.normalized_variance < *c.min_normalized_variance) {
    d.reason = fmt("sharpness (normalised variance) %.3g below the %g floor", q.normalized_variance,
                   *c.min_normalized_variance);
    return d;
  }
  if (std::string why = jitter_refusal(q.snr, c.max_jitter_px); !why.empty()) {
    d.reason = std::move(why);
    return d;
  }
  if (c.require_settled) {
    if (settling == nullptr) {
      d.reason = "filament settling unknown";
      return d;
    }
    if (!settling->settled) {
      d.reason = "filament not settled: " + settling->reason;
      return d;
    }
  }
  d.ok = true;
  d.reason = fmt("SNR %.1f dB meets the %g dB floor", q.snr.snr_db, c.min_snr_db);
  if (c.max_jitter_px) {
    d.reason +=
        fmt(", scan-line jitter %.2f px within the %g px limit", q.snr.jitter_px, *c.max_jitter_px);
  }
  return d;
}

QualityMonitor::QualityMonitor(QualityMonitorConfig config) : config_(std::move(config)) {
  if (config_.history_capacity == 0) {
    throw std::invalid_argument("quality monitor: history_capacity must be at least 1");
  }
  check_max_jitter_px(config_.gate.max_jitter_px);
}

const FrameQuality& QualityMonitor::add_frame(const core::Frame& frame) {
  FrameQuality q;
  q.sequence = frame.header.sequence;
  const std::int64_t t_ns =
      frame.header.scan_end_ns != 0 ? frame.header.scan_end_ns : frame.header.scan_start_ns;
  q.t_s = double(t_ns) * 1e-9;
  q.snr = estimate_snr(frame.image, config_.snr);
  q.normalized_variance =
      sharpness(frame.image, SharpnessFunction::normalized_variance, config_.snr.roi);
  return add(q);
}

const FrameQuality& QualityMonitor::add(const FrameQuality& q) {
  if (!history_.empty() && q.t_s < history_.back().t_s) {
    throw std::invalid_argument("quality monitor: frame " + std::to_string(q.sequence) +
                                " is older than the previous one");
  }
  history_.push_back(q);
  while (history_.size() > config_.history_capacity) history_.pop_front();
  return history_.back();
}

void QualityMonitor::mark_filament_on(double t_s) { t0_s_ = t_s; }

void QualityMonitor::reset() {
  history_.clear();
  t0_s_.reset();
}

std::optional<FrameQuality> QualityMonitor::latest() const {
  if (history_.empty()) return std::nullopt;
  return history_.back();
}

std::vector<SnrSample> QualityMonitor::series() const {
  std::vector<SnrSample> s;
  s.reserve(history_.size());
  for (const auto& q : history_) {
    s.push_back({q.t_s, q.snr.snr_db, q.sequence, q.snr.white_noise_std, q.snr.line_noise_fraction,
                 q.snr.scan_correlation, q.snr.jitter_px});
  }
  return s;
}

SettlingResult QualityMonitor::settling() const {
  return detect_settling(series(), config_.settling, t0_s_);
}

GateDecision QualityMonitor::gate(std::optional<double> now_s) const {
  if (history_.empty()) {
    GateDecision d;
    d.reason = "no frame has been analysed yet";
    return d;
  }
  if (config_.gate.require_settled) {
    const SettlingResult s = settling();
    return evaluate_gate(history_.back(), config_.gate, &s, now_s);
  }
  return evaluate_gate(history_.back(), config_.gate, nullptr, now_s);
}

}  // namespace semservo::vision
