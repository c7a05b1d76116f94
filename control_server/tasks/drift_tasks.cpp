// drift-compensation (thesis 3.4): every frame registered against a reference (or an anchor
// region of it) with one reused registration engine, a constant-velocity drift model between
// estimates, optional cancellation at the source through the beam shift, the trajectory as
// progress metrics and CSV, and drift-corrected frames written to the run directory.
#include <cmath>
#include <fstream>
#include <limits>
#include <sstream>

#include <fmt/format.h>

#include "semservo/io/image_file.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/drift_model.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/warp.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

core::Result<cv::Rect> parse_roi(const std::string& text) {
  if (text.empty()) return cv::Rect{};
  std::vector<int> v;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      v.push_back(std::stoi(item));
    } catch (...) {
      v.clear();
      break;
    }
  }
  if (v.size() != 4 || v[0] < 0 || v[1] < 0 || v[2] < 16 || v[3] < 16) {
    return Error(Errc::invalid_argument, fmt::format("anchor '{}' is not x,y,w,h in pixels with w, h >= 16", text));
  }
  return cv::Rect(v[0], v[1], v[2], v[3]);
}

double mid_scan_s(const core::Frame& f) {
  return 0.5e-9 * static_cast<double>(f.header.scan_start_ns + f.header.scan_end_ns);
}

class DriftCompensation final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    const auto& p = ctx.params();
    const std::int64_t n = p.integer("frames");
    const double duration_s = p.number("duration_s");
    const bool at_source = p.flag("cancel_at_source");
    const std::int64_t save_every = p.integer("save_every");
    const double min_conf = p.number("min_confidence");
    const auto timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
    vision::RegistrationOptions ro;
    try {
      ro.method = vision::parse_registration_method(p.text("method"));
    } catch (const std::exception& e) {
      return Error(Errc::invalid_argument, e.what());
    }
    auto roi = parse_roi(p.text("anchor"));
    if (!roi) return roi.error();
    ro.roi = *roi;
    FrameSource& src = ctx.frames();

    ctx.plot({"drift", "Drift trajectory", "t_s", {"dx_px", "dy_px"}, "time (s)", "drift (px)", {}});
    ctx.plot({"drift_confidence", "Registration confidence", "t_s", {"confidence"}, "time (s)", "confidence", {}});

    // Reference: the first frame the quality gate passes.
    core::FramePtr ref;
    std::int64_t rejected = 0;
    while (!ref) {
      auto f = ctx.next_frame(timeout);
      if (!f) return f.error();
      const QualityVerdict v = ctx.quality(**f);
      if (v.passed) {
        ref = *f;
      } else if (++rejected >= p.integer("max_rejected")) {
        return Error(Errc::failed_precondition, "drift-compensation refused: no reference frame passed the quality gate; " + v.reason);
      }
    }
    const cv::Rect full(0, 0, ref->image.cols, ref->image.rows);
    if (!ro.roi.empty() && (ro.roi & full) != ro.roi) {
      return Error(Errc::invalid_argument, fmt::format("anchor {},{},{},{} lies outside the {}x{} frame", ro.roi.x, ro.roi.y,
                                                       ro.roi.width, ro.roi.height, full.width, full.height));
    }
    vision::Registrar engine(ro);
    engine.set_reference(ref->image);
    (void)ctx.save_frame("reference", *ref);
    const double t_ref = mid_scan_s(*ref);
    const double pixel_um = ref->header.pixel_size_nm * 1e-3;
    const double shift0_x = src.get_param("beam_shift_x_um").value_or(0);
    const double shift0_y = src.get_param("beam_shift_y_um").value_or(0);
    double applied_x_px = 0, applied_y_px = 0;  // beam shift in force for the next frames, px

    vision::LinearDriftModel model(static_cast<std::size_t>(p.integer("model_window")));
    std::ofstream csv(ctx.run_dir().path() / "trajectory.csv");
    csv << "frame_sequence,t_s,dx_px,dy_px,rotation_deg,confidence,estimated,residual_dx_px,residual_dy_px,"
           "beam_shift_x_um,beam_shift_y_um\n";

    std::int64_t seen = 0, refused = 0, estimated = 0;
    double conf_sum = 0, last_t = 0, frame_period = 0, prev_t = t_ref;
    core::Status end;
    vision::DriftPrediction last_pred;
    while (n == 0 || seen < n) {
      auto f = ctx.next_frame(timeout);
      if (!f) {
        end = f.error();
        break;
      }
      const core::Frame& fr = **f;
      const double t = mid_scan_s(fr) - t_ref;
      if (!std::isnan(duration_s) && t > duration_s) break;
      ++seen;
      frame_period = t - (prev_t - t_ref);
      prev_t = mid_scan_s(fr);
      Progress pr;
      pr.iteration = static_cast<std::uint32_t>(seen);
      pr.frame_sequence = fr.header.sequence;
      pr.fraction = n > 0 ? double(seen) / double(n) : -1;
      const QualityVerdict v = ctx.quality(fr);
      if (!v.passed) {
        ++rejected;
        pr.message = "skipped: " + v.reason;
        ctx.progress(pr);
        continue;
      }
      if (fr.image.size() != ref->image.size()) {
        end = Error(Errc::failed_precondition, fmt::format("frame size changed from {}x{} to {}x{} during the run", ref->image.cols,
                                                           ref->image.rows, fr.image.cols, fr.image.rows));
        break;
      }
      vision::Registration r = engine.register_frame(fr.image);
      const bool ok = r.ok && r.confidence >= min_conf;
      double dx, dy, rot, conf = ok ? r.confidence : 0;
      if (ok) {
        // Total drift = what the beam shift already cancels + the residual in the image.
        dx = applied_x_px + r.dx_px;
        dy = applied_y_px + r.dy_px;
        rot = r.rotation_deg;
        model.add({t, dx, dy, rot, std::max(1e-3, r.confidence)});
        ++estimated;
        conf_sum += r.confidence;
      } else {
        ++refused;
        const auto pd = model.predict(t);
        dx = pd.dx_px;
        dy = pd.dy_px;
        rot = pd.rotation_deg;
      }
      last_t = t;
      csv << fmt::format("{},{:.6f},{:.5f},{:.5f},{:.5f},{:.4f},{},{:.5f},{:.5f},{:.5f},{:.5f}\n", fr.header.sequence, t, dx, dy,
                         rot, conf, ok ? 1 : 0, dx - applied_x_px, dy - applied_y_px, shift0_x - applied_x_px * pixel_um,
                         shift0_y - applied_y_px * pixel_um);
      // Corrected frame: undo the residual motion in the image (eq. 3.21).
      if (save_every > 0 && seen % save_every == 0) {
        cv::Matx33d H = cv::Matx33d::eye();
        H(0, 2) = dx - applied_x_px;
        H(1, 2) = dy - applied_y_px;
        auto c = vision::correct_drift(fr.image, H);
        core::Frame out{fr.header, c.image};
        (void)ctx.save_frame(fmt::format("corrected_{:05d}", seen), out, {{"dx_px", dx}, {"dy_px", dy}});
      }
      // Cancel at the source: hold the field by moving the scan to the drift predicted for the
      // next frame's mid-scan time.
      if (at_source && model.size() > 0) {
        last_pred = model.predict(t + std::max(0.0, frame_period));
        // A positive beam shift moves the content by -shift in the image (measured on the simulator).
        const double sx = shift0_x - last_pred.dx_px * pixel_um, sy = shift0_y - last_pred.dy_px * pixel_um;
        auto a = ctx.set_param("beam_shift_x_um", sx);
        auto b = ctx.set_param("beam_shift_y_um", sy);
        if (!a || !b) {
          end = Error(Errc::failed_precondition, "cannot cancel drift at the source: " + (!a ? a.error() : b.error()).message());
          break;
        }
        applied_x_px = -(a->value - shift0_x) / pixel_um;
        applied_y_px = -(b->value - shift0_y) / pixel_um;
      }
      pr.metrics = {{"t_s", t}, {"dx_px", dx}, {"dy_px", dy}, {"rotation_deg", rot}, {"confidence", conf},
                    {"estimated", ok ? 1.0 : 0.0}};
      pr.message = ok ? fmt::format("t {:.2f} s: drift ({:.3f}, {:.3f}) px", t, dx, dy)
                      : fmt::format("t {:.2f} s: registration refused ({}), predicted ({:.3f}, {:.3f}) px", t,
                                    r.reason.empty() ? "low confidence" : r.reason, dx, dy);
      ctx.progress(pr);
    }
    csv.close();
    if (at_source && p.flag("restore_beam_shift")) {
      (void)ctx.set_param("beam_shift_x_um", shift0_x);
      (void)ctx.set_param("beam_shift_y_um", shift0_y);
    }
    const auto pd = model.predict(last_t);
    ctx.result_metric("frames", static_cast<double>(seen));
    ctx.result_metric("estimated", static_cast<double>(estimated));
    ctx.result_metric("refused", static_cast<double>(refused));
    ctx.result_metric("rejected_by_gate", static_cast<double>(rejected));
    ctx.result_metric("duration_s", last_t);
    ctx.result_metric("dx_px", pd.dx_px);
    ctx.result_metric("dy_px", pd.dy_px);
    ctx.result_metric("vx_px_per_s", pd.vx_px_per_s);
    ctx.result_metric("vy_px_per_s", pd.vy_px_per_s);
    ctx.result_metric("pixel_size_nm", ref->header.pixel_size_nm);
    ctx.result_metric("t_ref_s", t_ref);  // scan time of the reference (trajectory t_s is relative to it)
    if (estimated > 0) ctx.result_metric("confidence_mean", conf_sum / double(estimated));
    if (at_source) {
      ctx.result_metric("beam_shift_x_um", shift0_x - applied_x_px * pixel_um);
      ctx.result_metric("beam_shift_y_um", shift0_y - applied_y_px * pixel_um);
    }
    ctx.result_info("method", p.text("method"));
    ctx.result_info("trajectory", "trajectory.csv");
    if (end && end.code == make_error_code(Errc::cancelled) && n == 0 && std::isnan(duration_s) && seen > 0) end = {};
    if (end) return end;
    if (seen > 0 && estimated == 0) {
      return Error(Errc::failed_precondition, fmt::format("no frame of {} could be registered ({} rejected by the quality gate, {} refused)",
                                                          seen, rejected, refused));
    }
    return {};
  }
};

}  // namespace

core::Status register_drift_tasks(TaskRegistry& reg) {
  TaskInfo t;
  t.name = "drift-compensation";
  t.description = "estimate drift on every frame against a reference, predict it and optionally cancel it by beam shift";
  t.moves_hardware = true;  // beam shift when cancel_at_source; the lease keeps focus tasks out
  t.params = {integer_param("frames", 50, 0, 100000000, "", "frames to process (0: until cancelled or duration_s)"),
              number_param("duration_s", kNaN, 0, 1e7, "s", "stop after this much scan time"),
              text_param("method", "phase", vision::registration_method_names(), "registration method"),
              text_param("anchor", "", {}, "anchor region x,y,w,h in the reference (empty: whole image)"),
              flag_param("cancel_at_source", false, "hold the field by updating beam_shift_x_um/beam_shift_y_um"),
              flag_param("restore_beam_shift", false, "put the beam shift back when the run ends"),
              number_param("min_confidence", 0, 0, 1e9, "", "estimates below this confidence are refused"),
              integer_param("model_window", 10, 2, 10000, "", "estimates in the constant-velocity fit"),
              integer_param("save_every", 10, 0, 1000000, "", "write every Nth drift-corrected frame (0: none)"),
              integer_param("max_rejected", 20, 1, 1000000, "", "give up when this many reference candidates fail the gate"),
              integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame")};
  t.make = [] { return std::make_unique<DriftCompensation>(); };
  return reg.add(std::move(t));
}

}  // namespace semservo::tasks
