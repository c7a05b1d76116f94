// drift-compensation (thesis 3.4): every frame registered against a reference (or an anchor
// region of it) with one reused registration engine, a constant-velocity drift model between
// estimates, optional cancellation at the source through the beam shift, the trajectory as
// progress metrics and CSV, and drift-corrected frames written to the run directory.
#include <algorithm>
#include <cmath>
#include <deque>
#include <fstream>
#include <limits>
#include <sstream>

#include <fmt/format.h>

#include "semservo/io/image_file.hpp"
#include "semservo/io/rect.hpp"
#include "semservo/tasks/builtin.hpp"
#include "semservo/vision/drift_model.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/warp.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

/// The anchor region: x,y,w,h with room for the correlation (w, h >= 16); empty = whole image.
core::Result<cv::Rect> parse_roi(const std::string& text) {
  auto r = io::parse_rect(text, "anchor");
  if (r && !r->empty() && (r->width < 16 || r->height < 16)) {
    return Error(Errc::invalid_argument,
                 fmt::format("anchor '{}' is not x,y,w,h in pixels with w, h >= 16", text));
  }
  return r;
}

double mid_scan_s(const core::Frame& f) {
  return 0.5e-9 * static_cast<double>(f.header.scan_start_ns + f.header.scan_end_ns);
}

/// Image response to the beam shift: content displacement (px) per um of shift, columns x, y.
/// Nominal for a scan rotated by theta: content moves by -R(theta)^T * shift / pixel size.
cv::Matx22d nominal_shift_response(double pixel_um, double rotation_deg) {
  const double th = rotation_deg * CV_PI / 180.0, c = std::cos(th), s = std::sin(th);
  return cv::Matx22d(-c, -s, s, -c) * (1.0 / pixel_um);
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

    ctx.plot(
        {"drift", "Drift trajectory", "t_s", {"dx_px", "dy_px"}, "time (s)", "drift (px)", {}});
    ctx.plot({"drift_confidence",
              "Registration confidence",
              "t_s",
              {"confidence"},
              "time (s)",
              "confidence",
              {}});

    // Reference: the first frame the quality gate passes.
    core::FramePtr ref;
    std::int64_t ref_rejected = 0;  // frames the gate rejected while choosing the reference
    while (!ref) {
      auto f = ctx.next_frame(timeout);
      if (!f) return f.error();
      const QualityVerdict v = ctx.quality(**f);
      if (v.passed) {
        ref = *f;
      } else if (++ref_rejected >= p.integer("max_rejected")) {
        return Error(
            Errc::failed_precondition,
            "drift-compensation refused: no reference frame passed the quality gate; " + v.reason);
      }
    }
    const cv::Rect full(0, 0, ref->image.cols, ref->image.rows);
    if (!ro.roi.empty() && (ro.roi & full) != ro.roi) {
      return Error(Errc::invalid_argument,
                   fmt::format("anchor {},{},{},{} lies outside the {}x{} frame", ro.roi.x,
                               ro.roi.y, ro.roi.width, ro.roi.height, full.width, full.height));
    }
    vision::Registrar engine(ro);
    engine.set_reference(ref->image);
    // Planning the transforms for the first reference can take a while; the reference is the
    // next frame passing the gate after that, so the run starts from a current field.
    for (;;) {
      auto f = ctx.next_frame(timeout);
      if (!f) return f.error();
      if ((*f)->image.size() == ref->image.size() && ctx.quality(**f).passed) {
        ref = *f;
        engine.set_reference(ref->image);
        break;
      }
      if (++ref_rejected >= p.integer("max_rejected")) {
        return Error(Errc::failed_precondition,
                     "drift-compensation refused: no reference frame passed the quality gate");
      }
    }
    (void)ctx.save_frame("reference", *ref);
    const double t_ref = mid_scan_s(*ref);
    const double pixel_um = ref->header.pixel_size_nm * 1e-3;
    const double shift0_x = src.get_param("beam_shift_x_um").value_or(0);
    const double shift0_y = src.get_param("beam_shift_y_um").value_or(0);
    // Beam shift in force for the frames next_frame() returns, relative to the start.
    double dsx_um = 0, dsy_um = 0;
    // Content displacement (px) per um of beam shift. The scan rotation in the header is only the
    // set one (the lens adds a working-distance dependent rotation), so it is measured.
    cv::Matx22d J = nominal_shift_response(pixel_um, ref->header.scan_rotation_deg);
    // Frames the command latency makes us wait for: from the last command to its first frame.
    std::uint64_t latency_frames = 1;
    std::deque<std::uint64_t> latencies;  // observed, most recent last
    auto observe_latency = [&](std::uint64_t frames) {
      latencies.push_back(frames);
      if (latencies.size() > 5) latencies.pop_front();
      std::vector<std::uint64_t> v(latencies.begin(), latencies.end());
      std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
      latency_frames =
          v[v.size() / 2];  // the median: one late frame does not swing the next command
    };
    // First frame sequence that shows the last command: the image server reports the first frame
    // whose scan starts after it (a frame carries the number and settings it was started with, so
    // the frame in flight at the command keeps an older number).
    std::uint64_t fresh_from = 0;
    std::uint64_t command_seq = 0;  // frame the last command was computed from (0: none yet)
    auto next_fresh = [&]() -> core::Result<core::FramePtr> {
      for (;;) {
        auto f = ctx.next_frame(timeout);
        if (!f || (*f)->header.sequence >= fresh_from) return f;
      }
    };
    auto command_shift = [&](double x_um, double y_um, std::uint64_t now_seq) -> core::Status {
      auto a = ctx.set_param("beam_shift_x_um", shift0_x + x_um);
      auto b = ctx.set_param("beam_shift_y_um", shift0_y + y_um);
      if (!a || !b)
        return Error(Errc::failed_precondition, "cannot cancel drift at the source: " +
                                                    (!a ? a.error() : b.error()).message());
      dsx_um = a->value - shift0_x;
      dsy_um = b->value - shift0_y;
      fresh_from = std::max(a->effective_from_sequence, b->effective_from_sequence);
      if (latencies.empty() && fresh_from > now_seq) latency_frames = fresh_from - now_seq;
      command_seq = now_seq;
      return {};
    };

    vision::LinearDriftModel model(static_cast<std::size_t>(p.integer("model_window")));
    double frame_period = 0,
           prev_t = t_ref;  // scan time per frame sequence number; last frame's mid-scan
    std::uint64_t prev_seq = ref->header.sequence;
    if (at_source) {
      // Calibrate the response: a frame at the start shift, one shifted along x, one along y,
      // one back at the start; the drift during them is interpolated between the first and last.
      const double step_px = p.number("calibration_step_px");
      const double a_um = step_px * pixel_um;
      struct Cal {
        double t, rx, ry, sx, sy;
        std::uint64_t seq;
      };
      std::vector<Cal> cal;
      const double steps[4][2] = {{0, 0}, {a_um, 0}, {0, a_um}, {0, 0}};
      std::uint64_t seq = ref->header.sequence;
      for (const auto& st : steps) {
        if (auto e = command_shift(st[0], st[1], seq)) return e;
        auto f = next_fresh();
        if (!f) return f.error();
        const vision::Registration r = engine.register_frame((*f)->image);
        if (!r.ok || r.confidence < min_conf) {
          (void)command_shift(0, 0, seq);
          return Error(
              Errc::failed_precondition,
              fmt::format(
                  "beam-shift calibration failed: frame {} with a shift of ({:.4f}, {:.4f}) um "
                  "could not be registered ({})",
                  (*f)->header.sequence, dsx_um, dsy_um,
                  r.reason.empty() ? "low confidence" : r.reason));
        }
        if ((*f)->header.sequence > seq) observe_latency((*f)->header.sequence - seq);
        seq = (*f)->header.sequence;
        cal.push_back({mid_scan_s(**f) - t_ref, r.dx_px, r.dy_px, dsx_um, dsy_um, seq});
      }
      auto drift_at = [&](double t) {
        const double w = (t - cal[0].t) / std::max(1e-9, cal[3].t - cal[0].t);
        return cv::Vec2d(cal[0].rx + w * (cal[3].rx - cal[0].rx),
                         cal[0].ry + w * (cal[3].ry - cal[0].ry));
      };
      const cv::Vec2d dxr =
          (cv::Vec2d(cal[1].rx, cal[1].ry) - drift_at(cal[1].t)) * (1.0 / cal[1].sx);
      const cv::Vec2d dyr =
          (cv::Vec2d(cal[2].rx, cal[2].ry) - drift_at(cal[2].t)) * (1.0 / cal[2].sy);
      const cv::Matx22d Jm(dxr[0], dyr[0], dxr[1], dyr[1]);
      // Sanity: each axis moves the image by about the step (a shift of one pixel size is one px).
      const double gx = std::hypot(dxr[0], dxr[1]) * pixel_um,
                   gy = std::hypot(dyr[0], dyr[1]) * pixel_um;
      const double det = cv::determinant(Jm) * pixel_um * pixel_um;
      if (!(gx > 0.5 && gx < 2 && gy > 0.5 && gy < 2 && std::abs(det) > 0.25)) {
        (void)command_shift(0, 0, seq);
        return Error(Errc::failed_precondition,
                     fmt::format("beam-shift calibration failed: a {:.2f} px step moved the image "
                                 "by {:.2f} px along x and {:.2f} px along y "
                                 "(expected about {:.2f}; the beam shift does not move the image "
                                 "as a scan offset should)",
                                 step_px, gx * step_px, gy * step_px, step_px));
      }
      J = Jm;
      ctx.result_metric("shift_response_rotation_deg",
                        std::atan2(J(1, 0), -J(0, 0)) * 180.0 / CV_PI);
      ctx.result_metric("shift_response_scale", 0.5 * (gx + gy));
      for (const Cal& c : cal) {
        const cv::Vec2d d = cv::Vec2d(c.rx, c.ry) - J * cv::Vec2d(c.sx, c.sy);
        model.add({c.t, d[0], d[1], 0, 1});
      }
      // Hold the field from the first frame of the run on.
      frame_period =
          (cal[3].t - cal[0].t) / double(std::max<std::uint64_t>(1, cal[3].seq - cal[0].seq));
      const auto pd = model.predict(cal[3].t + double(latency_frames) * frame_period);
      const cv::Vec2d s_um = J.inv() * cv::Vec2d(-pd.dx_px, -pd.dy_px);
      if (auto e = command_shift(s_um[0], s_um[1], seq)) return e;
      prev_t = t_ref + cal[3].t;
      prev_seq = seq;
    }

    std::ofstream csv(ctx.run_dir().path() / "trajectory.csv");
    csv << "frame_sequence,t_s,dx_px,dy_px,rotation_deg,confidence,estimated,residual_dx_px,"
           "residual_dy_px,"
           "beam_shift_x_um,beam_shift_y_um\n";

    std::int64_t seen = 0, rejected = 0, refused = 0, estimated = 0;
    double conf_sum = 0, last_t = 0;
    core::Status end;
    vision::DriftPrediction last_pred;
    while (n == 0 || seen < n) {
      auto f = next_fresh();
      if (!f) {
        end = f.error();
        break;
      }
      const core::Frame& fr = **f;
      const double t = mid_scan_s(fr) - t_ref;
      if (!std::isnan(duration_s) && t > duration_s) break;
      ++seen;
      // Scan time per frame sequence number (the frames between commands are skipped).
      if (fr.header.sequence > prev_seq)
        frame_period = (mid_scan_s(fr) - prev_t) / double(fr.header.sequence - prev_seq);
      prev_t = mid_scan_s(fr);
      prev_seq = fr.header.sequence;
      // Observed latency from the frame a command was computed from to the frame that shows it
      // (includes the frames the loop falls behind by); the next command predicts that far.
      if (at_source && command_seq > 0 && fr.header.sequence > command_seq)
        observe_latency(fr.header.sequence - command_seq);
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
        end = Error(Errc::failed_precondition,
                    fmt::format("frame size changed from {}x{} to {}x{} during the run",
                                ref->image.cols, ref->image.rows, fr.image.cols, fr.image.rows));
        break;
      }
      vision::Registration r = engine.register_frame(fr.image);
      const bool ok = r.ok && r.confidence >= min_conf;
      double dx, dy, rot, conf = ok ? r.confidence : 0;
      if (ok) {
        // Total drift = the residual in the image minus what the beam shift in force adds.
        const cv::Vec2d d = cv::Vec2d(r.dx_px, r.dy_px) - J * cv::Vec2d(dsx_um, dsy_um);
        dx = d[0];
        dy = d[1];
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
      const cv::Vec2d applied = J * cv::Vec2d(dsx_um, dsy_um);  // image motion the shift adds, px
      const double res_x = dx + applied[0], res_y = dy + applied[1];
      csv << fmt::format("{},{:.6f},{:.5f},{:.5f},{:.5f},{:.4f},{},{:.5f},{:.5f},{:.5f},{:.5f}\n",
                         fr.header.sequence, t, dx, dy, rot, conf, ok ? 1 : 0, res_x, res_y,
                         shift0_x + dsx_um, shift0_y + dsy_um);
      // Corrected frame: undo the residual motion in the image (eq. 3.21).
      std::int64_t saved_corrected = 0;  // index of the corrected frame written for this frame
      if (save_every > 0 && seen % save_every == 0) {
        cv::Matx33d H = cv::Matx33d::eye();
        H(0, 2) = res_x;
        H(1, 2) = res_y;
        auto c = vision::correct_drift(fr.image, H);
        core::Frame out{fr.header, c.image};
        if (!ctx.save_frame(fmt::format("corrected_{:05d}", seen), out,
                            {{"dx_px", dx}, {"dy_px", dy}}))
          saved_corrected = seen;
      }
      // Cancel at the source: move the scan by the drift predicted for the mid-scan time of the
      // first frame the command can act on (the command latency is measured on every command).
      if (at_source && model.size() > 0) {
        last_pred = model.predict(t + double(latency_frames) * std::max(0.0, frame_period));
        const cv::Vec2d s_um = J.inv() * cv::Vec2d(-last_pred.dx_px, -last_pred.dy_px);
        if (auto e = command_shift(s_um[0], s_um[1], fr.header.sequence)) {
          end = e;
          break;
        }
      }
      pr.metrics = {{"t_s", t},
                    {"dx_px", dx},
                    {"dy_px", dy},
                    {"rotation_deg", rot},
                    {"confidence", conf},
                    {"estimated", ok ? 1.0 : 0.0},
                    {"residual_dx_px", res_x},
                    {"residual_dy_px", res_y}};
      // Watchers get the correction of every frame (warp frame frame_sequence by -residual) and
      // the name of the corrected frame written to the run directory, if any.
      if (saved_corrected > 0) pr.metrics["corrected_frame"] = static_cast<double>(saved_corrected);
      if (at_source) {
        pr.metrics["beam_shift_x_um"] = shift0_x + dsx_um;
        pr.metrics["beam_shift_y_um"] = shift0_y + dsy_um;
      }
      pr.message =
          ok ? fmt::format("t {:.2f} s: drift ({:.3f}, {:.3f}) px", t, dx, dy)
             : fmt::format("t {:.2f} s: registration refused ({}), predicted ({:.3f}, {:.3f}) px",
                           t, r.reason.empty() ? "low confidence" : r.reason, dx, dy);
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
    ctx.result_metric("rejected_for_reference", static_cast<double>(ref_rejected));
    ctx.result_metric("duration_s", last_t);
    ctx.result_metric("dx_px", pd.dx_px);
    ctx.result_metric("dy_px", pd.dy_px);
    ctx.result_metric("vx_px_per_s", pd.vx_px_per_s);
    ctx.result_metric("vy_px_per_s", pd.vy_px_per_s);
    ctx.result_metric("pixel_size_nm", ref->header.pixel_size_nm);
    ctx.result_metric("t_ref_s",
                      t_ref);  // scan time of the reference (trajectory t_s is relative to it)
    if (estimated > 0) ctx.result_metric("confidence_mean", conf_sum / double(estimated));
    if (at_source) {
      ctx.result_metric("beam_shift_x_um", shift0_x + dsx_um);
      ctx.result_metric("beam_shift_y_um", shift0_y + dsy_um);
    }
    ctx.result_info("method", p.text("method"));
    ctx.result_info("trajectory", "trajectory.csv");
    if (end && end.code == make_error_code(Errc::cancelled) && n == 0 && std::isnan(duration_s) &&
        seen > 0)
      end = {};
    if (end) return end;
    if (seen > 0 && estimated == 0) {
      return Error(
          Errc::failed_precondition,
          fmt::format(
              "no frame of {} could be registered ({} rejected by the quality gate, {} refused "
              "by the registration)",
              seen, rejected, refused));
    }
    return {};
  }
};

}  // namespace

core::Status register_drift_tasks(TaskRegistry& reg) {
  TaskInfo t;
  t.name = "drift-compensation";
  t.description =
      "estimate drift on every frame against a reference, predict it and optionally cancel it by "
      "beam shift";
  t.moves_hardware = true;  // beam shift when cancel_at_source; the lease keeps focus tasks out
  t.params = {
      integer_param("frames", 50, 0, 100000000, "",
                    "frames to process (0: until cancelled or duration_s)"),
      number_param("duration_s", kNaN, 0, 1e7, "s", "stop after this much scan time"),
      text_param("method", "phase", vision::registration_method_names(), "registration method"),
      text_param("anchor", "", {}, "anchor region x,y,w,h in the reference (empty: whole image)"),
      flag_param("cancel_at_source", false,
                 "hold the field by updating beam_shift_x_um/beam_shift_y_um"),
      flag_param("restore_beam_shift", false, "put the beam shift back when the run ends"),
      number_param("min_confidence", 0, 0, 1e9, "", "estimates below this confidence are refused"),
      number_param("calibration_step_px", 8, 0.5, 50, "px",
                   "beam-shift step that measures the shift-to-image response"),
      integer_param("model_window", 10, 2, 10000, "", "estimates in the constant-velocity fit"),
      integer_param("save_every", 10, 0, 1000000, "",
                    "write every Nth drift-corrected frame (0: none)"),
      integer_param("max_rejected", 20, 1, 1000000, "",
                    "give up when this many reference candidates fail the gate"),
      integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame")};
  t.make = [] { return std::make_unique<DriftCompensation>(); };
  return reg.add(std::move(t));
}

}  // namespace semservo::tasks
