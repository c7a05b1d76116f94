// quality-monitor: the SNR of every frame (thesis 3.2) against the quality gate.
#include <cmath>

#include <fmt/format.h>

#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/quality_monitor.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

QualityGate quality_gate(QualityCriteria c) {
  return [c](const core::Frame& f) {
    QualityVerdict v;
    v.threshold_db = c.min_snr_db;
    v.snr_db = vision::estimate_snr(f.image).snr_db;
    const vision::StructureEstimate s = vision::estimate_structure(f.image);
    v.structure_sigma = s.sigma;
    v.line_correlation = s.line_correlation;
    const bool structure = s.sigma >= c.min_structure_sigma;
    const bool snr = v.snr_db >= c.min_snr_db;
    v.passed = structure && snr;
    if (!structure) {
      v.reason = fmt::format(
          "frame {} holds no structure: its neighbour-line correlation {:.4f} is {:.1f} noise "
          "standard deviations, "
          "the gate needs {:g}",
          f.header.sequence, s.line_correlation, s.sigma, c.min_structure_sigma);
    } else if (!snr) {
      v.reason = fmt::format("frame {} SNR {:.1f} dB is below the gate's {:.1f} dB",
                             f.header.sequence, v.snr_db, c.min_snr_db);
    }
    return v;
  };
}

QualityGate snr_gate(double min_snr_db) {
  QualityCriteria c;
  c.min_snr_db = min_snr_db;
  return quality_gate(c);
}

namespace {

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
    // The SNR time series and its robust settling fit (thesis 3.3.4).
    vision::QualityMonitor monitor(mc);
    const auto timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
    ctx.plot(
        {"snr", "SNR of each frame", "frame", {"snr_db"}, "frame sequence", "SNR (dB)", {min_db}});

    double sum = 0, mn = INFINITY, mx = -INFINITY;
    std::int64_t passed = 0, seen = 0;
    core::FramePtr best, worst;
    double best_db = -INFINITY, worst_db = INFINITY;
    core::Status end;
    while (n == 0 || seen < n) {
      auto f = ctx.next_frame(timeout);
      if (!f) {
        end = f.error();
        break;
      }
      const core::Frame& frame = **f;
      const vision::SnrEstimate e = monitor.add_frame(frame).snr;
      const vision::GateDecision gate = monitor.gate();
      const bool ok = gate.ok;
      ++seen;
      passed += ok ? 1 : 0;
      sum += e.snr_db;
      mn = std::min(mn, e.snr_db);
      mx = std::max(mx, e.snr_db);
      if (e.snr_db > best_db) best_db = e.snr_db, best = *f;
      if (e.snr_db < worst_db) worst_db = e.snr_db, worst = *f;
      if (seen == 1 && p.flag("save_frames"))
        ctx.save_frame("first", frame, {{"snr_db", e.snr_db}});
      Progress pr;
      pr.iteration = static_cast<std::uint32_t>(seen);
      pr.frame_sequence = frame.header.sequence;
      pr.metrics = {{"snr_db", e.snr_db},
                    {"noise_std", e.noise_std},
                    {"signal_std", e.signal_std},
                    {"passed", ok ? 1.0 : 0.0}};
      pr.fraction = n > 0 ? static_cast<double>(seen) / static_cast<double>(n) : -1;
      pr.message = ok ? fmt::format("frame {}: {:.1f} dB (pass)", frame.header.sequence, e.snr_db)
                      : fmt::format("frame {}: {}", frame.header.sequence, gate.reason);
      ctx.progress(pr);
      if (e.method.size() > 0) ctx.result_info("method", e.method);
    }
    if (seen > 0) {
      ctx.result_metric("snr_db_mean", sum / static_cast<double>(seen));
      ctx.result_metric("snr_db_min", mn);
      ctx.result_metric("snr_db_max", mx);
      ctx.result_metric("pass_fraction", static_cast<double>(passed) / static_cast<double>(seen));
      ctx.result_metric("min_snr_db", min_db);
      const vision::SettlingResult st = monitor.settling();
      ctx.result_metric("settled", st.settled ? 1.0 : 0.0);
      if (st.settled) ctx.result_metric("settling_time_s", st.settling_time_s);
      ctx.result_metric("stable_snr_db", st.stable_snr_db);
      ctx.result_info("settling", st.reason);
      if (p.flag("save_frames")) {
        ctx.save_frame("best", *best, {{"snr_db", best_db}});
        ctx.save_frame("worst", *worst, {{"snr_db", worst_db}});
      }
    }
    ctx.result_metric("frames", static_cast<double>(seen));
    // Until cancelled (frames = 0) a cancel is the normal way to stop.
    if (auto st = streaming_end(end, n == 0, seen)) return st;
    if (seen > 0 && static_cast<double>(passed) / static_cast<double>(seen) < require) {
      return Error(Errc::failed_precondition,
                   fmt::format("quality gate: {} of {} frames reached {:.1f} dB (needed {:.0f}%)",
                               passed, seen, min_db, require * 100));
    }
    return {};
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
       text_param("method", "", {}, "SNR estimator (empty: the most accurate)"),
       integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame"),
       flag_param("save_frames", true, "save the first, best and worst frames as TIFF")}));
}

}  // namespace semservo::tasks
