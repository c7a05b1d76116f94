// quality-monitor: the SNR of every frame (thesis 3.2) against the quality gate.
#include <algorithm>
#include <cmath>
#include <optional>
#include <string>
#include <vector>

#include <fmt/format.h>

#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/quality_monitor.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

QualityGate quality_gate(QualityCriteria c) {
  // +inf is "no ceiling"; NaN and negative ceilings are refused here, not frame by frame.
  const std::optional<double> max_jitter_px =
      c.max_jitter_px == INFINITY ? std::nullopt : std::optional<double>(c.max_jitter_px);
  vision::check_max_jitter_px(max_jitter_px);
  return [c, max_jitter_px](const core::Frame& f) {
    QualityVerdict v;
    v.threshold_db = c.min_snr_db;
    const vision::SnrEstimate e = vision::estimate_snr(f.image);
    v.snr_db = e.snr_db;
    v.jitter_px = e.jitter_px;
    const vision::StructureEstimate s = vision::estimate_structure(f.image);
    v.structure_sigma = s.sigma;
    v.line_correlation = s.line_correlation;
    const bool structure = s.sigma >= c.min_structure_sigma;
    const bool snr = v.snr_db >= c.min_snr_db;
    const std::string jitter = vision::jitter_refusal(e, max_jitter_px);
    v.passed = structure && snr && jitter.empty();
    if (!structure) {
      v.reason = fmt::format(
          "frame {} holds no structure: its neighbour-line correlation {:.4f} is {:.1f} noise "
          "standard deviations, "
          "the gate needs {:g}",
          f.header.sequence, s.line_correlation, s.sigma, c.min_structure_sigma);
    } else if (!snr) {
      v.reason = fmt::format("frame {} SNR {:.1f} dB is below the gate's {:.1f} dB",
                             f.header.sequence, v.snr_db, c.min_snr_db);
    } else if (!jitter.empty()) {
      v.reason = fmt::format("frame {} {}", f.header.sequence, jitter);
    }
    return v;
  };
}

QualityGate snr_gate(double min_snr_db, QualityCriteria site) {
  site.min_snr_db = min_snr_db;
  return quality_gate(site);
}

namespace {

/// What a quality-monitor run has seen so far: SNR statistics, the best and worst frames, and the
/// noise structure's means and the largest jitter.
struct Tally {
  std::int64_t seen = 0, passed = 0;
  double sum_db = 0, min_db = INFINITY, max_db = -INFINITY;
  double sum_white = 0, sum_line = 0, sum_corr = 0, sum_jitter = 0, max_jitter = 0;
  core::FramePtr best, worst;

  void add(const core::FramePtr& f, const vision::SnrEstimate& e, bool ok) {
    ++seen;
    passed += ok ? 1 : 0;
    sum_db += e.snr_db;
    if (e.snr_db > max_db) max_db = e.snr_db, best = f;
    if (e.snr_db < min_db) min_db = e.snr_db, worst = f;
    sum_white += e.white_noise_std;
    sum_line += e.line_noise_fraction;
    sum_corr += e.scan_correlation;
    sum_jitter += e.jitter_px;
    max_jitter = std::max(max_jitter, e.jitter_px);
  }
  double pass_fraction() const { return static_cast<double>(passed) / static_cast<double>(seen); }
  double mean(double sum) const { return sum / static_cast<double>(seen); }
};

/// One frame's progress event: its SNR, noise structure and verdict.
Progress frame_progress(const core::Frame& frame, const vision::SnrEstimate& e,
                        const vision::GateDecision& gate, std::int64_t seen, std::int64_t n) {
  Progress pr;
  pr.iteration = static_cast<std::uint32_t>(seen);
  pr.frame_sequence = frame.header.sequence;
  for (const auto& [name, value] : vision::snr_fields(e)) pr.metrics[name] = value;
  pr.metrics["passed"] = gate.ok ? 1.0 : 0.0;
  pr.fraction = n > 0 ? static_cast<double>(seen) / static_cast<double>(n) : -1;
  pr.message = gate.ok ? fmt::format("frame {}: {:.1f} dB (pass)", frame.header.sequence, e.snr_db)
                       : fmt::format("frame {}: {}", frame.header.sequence, gate.reason);
  return pr;
}

class QualityMonitorTask final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    const std::int64_t n = p.integer("frames");
    const double min_db = p.number("min_snr_db");
    const double require = p.number("require_pass_fraction");
    vision::QualityMonitorConfig mc;
    mc.snr.method = p.text("method");
    mc.gate.min_snr_db = min_db;
    const double max_jitter = p.number("max_jitter_px");  // NaN: no limit
    if (!std::isnan(max_jitter)) mc.gate.max_jitter_px = max_jitter;
    // The SNR time series and its robust settling fit (thesis 3.3.4).
    vision::QualityMonitor monitor(mc);
    const auto timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
    ctx.plot(
        {"snr", "SNR of each frame", "frame", {"snr_db"}, "frame sequence", "SNR (dB)", {min_db}});
    ctx.plot({"noise_structure",
              "noise structure of each frame",
              "frame",
              {"line_noise_fraction", "scan_correlation"},
              "frame sequence",
              "share of noise variance / lag-1 correlation",
              {}});
    std::vector<double> jitter_lines;
    if (mc.gate.max_jitter_px) jitter_lines.push_back(*mc.gate.max_jitter_px);
    ctx.plot({"jitter",
              "scan-line jitter of each frame",
              "frame",
              {"jitter_px"},
              "frame sequence",
              "RMS jitter (px)",
              jitter_lines});

    Tally t;
    core::Status end;
    while (n == 0 || t.seen < n) {
      auto f = ctx.next_frame(timeout);
      if (!f) {
        end = f.error();
        break;
      }
      const core::Frame& frame = **f;
      const vision::SnrEstimate e = monitor.add_frame(frame).snr;
      const vision::GateDecision gate = monitor.gate();
      t.add(*f, e, gate.ok);
      if (t.seen == 1 && p.flag("save_frames"))
        ctx.save_frame("first", frame, {{"snr_db", e.snr_db}});
      ctx.progress(frame_progress(frame, e, gate, t.seen, n));
      if (e.method.size() > 0) ctx.result_info("method", e.method);
    }
    if (t.seen > 0) report(ctx, t, monitor, mc.gate);
    ctx.result_metric("frames", static_cast<double>(t.seen));
    // Until cancelled (frames = 0) a cancel is the normal way to stop.
    if (auto st = streaming_end(end, n == 0, t.seen)) return st;
    if (t.seen > 0 && t.pass_fraction() < require) {
      const std::string jitter = mc.gate.max_jitter_px
                                     ? fmt::format(" within {:g} px jitter", *mc.gate.max_jitter_px)
                                     : "";
      return Error(Errc::failed_precondition,
                   fmt::format("quality gate: {} of {} frames reached {:.1f} dB{} (needed {:.0f}%)",
                               t.passed, t.seen, min_db, jitter, require * 100));
    }
    return {};
  }

 private:
  static void report(TaskContext& ctx, const Tally& t, const vision::QualityMonitor& monitor,
                     const vision::QualityGateConfig& gate) {
    ctx.result_metric("snr_db_mean", t.mean(t.sum_db));
    ctx.result_metric("snr_db_min", t.min_db);
    ctx.result_metric("snr_db_max", t.max_db);
    ctx.result_metric("pass_fraction", t.pass_fraction());
    ctx.result_metric("min_snr_db", gate.min_snr_db);
    ctx.result_metric("white_noise_std_mean", t.mean(t.sum_white));
    ctx.result_metric("line_noise_fraction_mean", t.mean(t.sum_line));
    ctx.result_metric("scan_correlation_mean", t.mean(t.sum_corr));
    ctx.result_metric("jitter_px_mean", t.mean(t.sum_jitter));
    ctx.result_metric("jitter_px_max", t.max_jitter);
    if (gate.max_jitter_px) ctx.result_metric("max_jitter_px", *gate.max_jitter_px);
    const vision::SettlingResult st = monitor.settling();
    ctx.result_metric("settled", st.settled ? 1.0 : 0.0);
    if (st.settled) ctx.result_metric("settling_time_s", st.settling_time_s);
    ctx.result_metric("stable_snr_db", st.stable_snr_db);
    ctx.result_info("settling", st.reason);
    if (ctx.params().flag("save_frames")) {
      ctx.save_frame("best", *t.best, {{"snr_db", t.max_db}});
      ctx.save_frame("worst", *t.worst, {{"snr_db", t.min_db}});
    }
  }
};

}  // namespace

core::Status register_quality_tasks(TaskRegistry& reg) {
  return reg.add(task_info<QualityMonitorTask>(
      "quality-monitor", "estimate the SNR of every frame and check it against the quality gate",
      TaskAccess::frames,
      {integer_param("frames", 20, 0, 1000000, "", "frames to measure (0: until cancelled)"),
       number_param("min_snr_db", 6.0, -20, 60, "dB", "quality gate threshold"),
       number_param("require_pass_fraction", 0.0, 0, 1, "", "fail unless this fraction passes"),
       number_param("max_jitter_px", std::nan(""), 0, 100, "px",
                    "refuse frames whose RMS scan-line jitter is above this (NaN: no limit)"),
       text_param("method", "", {}, "SNR estimator (empty: the most accurate)"),
       integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame"),
       flag_param("save_frames", true, "save the first, best and worst frames as TIFF")}));
}

}  // namespace semservo::tasks
