// drift-compensation (thesis 3.4): every frame registered against a reference (or an anchor
// region of it) with one reused registration engine, a constant-velocity drift model between
// estimates, optional cancellation at the source through the beam shift, the trajectory as
// progress metrics and CSV, and drift-corrected frames written to the run directory.
#include <algorithm>
#include <cmath>
#include <deque>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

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

/// The drift task's parameters.
struct DriftOptions {
  std::int64_t frames = 0;  ///< 0: until cancelled or duration_s
  double duration_s = kNaN;
  bool at_source = false;  ///< cancel the drift through the beam shift
  bool restore_beam_shift = false;
  std::int64_t save_every = 0;
  double min_conf = 0;
  double calibration_step_px = 8;
  std::size_t model_window = 10;
  std::int64_t max_rejected = 20;
  std::chrono::milliseconds timeout{5000};
  std::string method;
  vision::RegistrationOptions ro;

  bool until_cancelled() const { return frames == 0 && std::isnan(duration_s); }
};

core::Result<DriftOptions> drift_options(const Params& p) {
  DriftOptions o;
  o.frames = p.integer("frames");
  o.duration_s = p.number("duration_s");
  o.at_source = p.flag("cancel_at_source");
  o.restore_beam_shift = p.flag("restore_beam_shift");
  o.save_every = p.integer("save_every");
  o.min_conf = p.number("min_confidence");
  o.calibration_step_px = p.number("calibration_step_px");
  o.model_window = static_cast<std::size_t>(p.integer("model_window"));
  o.max_rejected = p.integer("max_rejected");
  o.timeout = std::chrono::milliseconds(p.integer("timeout_ms"));
  o.method = p.text("method");
  try {
    o.ro.method = vision::parse_registration_method(o.method);
  } catch (const std::exception& e) {
    return Error(Errc::invalid_argument, e.what());
  }
  auto roi = parse_roi(p.text("anchor"));
  if (!roi) return roi.error();
  o.ro.roi = *roi;
  return o;
}

/// The reference frame and the registration engine planned for it.
struct Reference {
  core::FramePtr frame;
  vision::Registrar engine{vision::RegistrationOptions{}};
  std::int64_t rejected = 0;  ///< frames the gate rejected while choosing the reference
};

/// The reference: the first frame the quality gate passes. Planning the transforms for it can
/// take a while; the reference is the next frame passing the gate after that, so the run starts
/// from a current field.
core::Result<Reference> select_reference(TaskContext& ctx, const DriftOptions& o) {
  Reference ref;
  while (!ref.frame) {
    auto f = ctx.next_frame(o.timeout);
    if (!f) return f.error();
    const QualityVerdict v = ctx.quality(**f);
    if (v.passed) {
      ref.frame = *f;
    } else if (++ref.rejected >= o.max_rejected) {
      return Error(
          Errc::failed_precondition,
          "drift-compensation refused: no reference frame passed the quality gate; " + v.reason);
    }
  }
  const cv::Rect full(0, 0, ref.frame->image.cols, ref.frame->image.rows);
  const cv::Rect& roi = o.ro.roi;
  if (!roi.empty() && (roi & full) != roi) {
    return Error(Errc::invalid_argument,
                 fmt::format("anchor {},{},{},{} lies outside the {}x{} frame", roi.x, roi.y,
                             roi.width, roi.height, full.width, full.height));
  }
  ref.engine = vision::Registrar(o.ro);
  ref.engine.set_reference(ref.frame->image);
  for (;;) {
    auto f = ctx.next_frame(o.timeout);
    if (!f) return f.error();
    if ((*f)->image.size() == ref.frame->image.size() && ctx.quality(**f).passed) {
      ref.frame = *f;
      ref.engine.set_reference(ref.frame->image);
      return ref;
    }
    if (++ref.rejected >= o.max_rejected) {
      return Error(Errc::failed_precondition,
                   "drift-compensation refused: no reference frame passed the quality gate");
    }
  }
}

/// The beam shift the task commands, relative to the shift at the start, and the command
/// latency: frames from the last command to its first frame.
class BeamShift {
 public:
  /// Each command sets `fresh_from` to the first frame sequence that shows it.
  BeamShift(TaskContext& ctx, std::uint64_t& fresh_from)
      : ctx_(ctx),
        fresh_from_(fresh_from),
        x0_um_(ctx.frames().get_param("beam_shift_x_um").value_or(0)),
        y0_um_(ctx.frames().get_param("beam_shift_y_um").value_or(0)) {}

  /// Commands the shift (x_um, y_um) relative to the start, computed from frame `now_seq`.
  core::Status command(double x_um, double y_um, std::uint64_t now_seq) {
    auto a = ctx_.set_param("beam_shift_x_um", x0_um_ + x_um);
    auto b = ctx_.set_param("beam_shift_y_um", y0_um_ + y_um);
    if (!a || !b)
      return Error(Errc::failed_precondition,
                   "cannot cancel drift at the source: " + (!a ? a.error() : b.error()).message());
    applied_um_ = {a->value - x0_um_, b->value - y0_um_};
    fresh_from_ = std::max(a->effective_from_sequence, b->effective_from_sequence);
    if (latencies_.empty() && fresh_from_ > now_seq) latency_frames_ = fresh_from_ - now_seq;
    command_seq_ = now_seq;
    return {};
  }

  /// A latency seen, in frames. The median of the last five counts: one late frame does not
  /// swing the next command.
  void observe_latency(std::uint64_t frames) {
    latencies_.push_back(frames);
    if (latencies_.size() > 5) latencies_.pop_front();
    std::vector<std::uint64_t> v(latencies_.begin(), latencies_.end());
    std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
    latency_frames_ = v[v.size() / 2];
  }

  /// Puts the beam shift back where the run found it.
  void restore() {
    (void)ctx_.set_param("beam_shift_x_um", x0_um_);
    (void)ctx_.set_param("beam_shift_y_um", y0_um_);
  }

  /// The shift in force for the fresh frames, relative to the start (um).
  cv::Vec2d applied_um() const { return applied_um_; }
  double x_um() const { return x0_um_ + applied_um_[0]; }  ///< the beam_shift_x_um in force
  double y_um() const { return y0_um_ + applied_um_[1]; }  ///< the beam_shift_y_um in force
  std::uint64_t latency_frames() const { return latency_frames_; }
  /// The frame the last command was computed from (0: none yet).
  std::uint64_t command_seq() const { return command_seq_; }

 private:
  TaskContext& ctx_;
  std::uint64_t& fresh_from_;
  const double x0_um_, y0_um_;
  cv::Vec2d applied_um_{0, 0};
  std::uint64_t latency_frames_ = 1;
  std::deque<std::uint64_t> latencies_;  // observed, most recent last
  std::uint64_t command_seq_ = 0;
};

/// What the calibration and the compensation loop work with.
struct DriftRig {
  TaskContext& ctx;
  const DriftOptions& o;
  Reference& ref;
  BeamShift& shift;
  /// The next frame that shows the last beam-shift command.
  std::function<core::Result<core::FramePtr>()> next_fresh;
  double t_ref = 0;  ///< mid-scan time of the reference (s); the trajectory's t_s counts from it
  double pixel_um = 0;
};

/// The measured image response to the beam shift and the frames that measured it.
struct ShiftResponse {
  struct Sample {
    double t, rx, ry, sx, sy;  // time from the reference, registration (px), shift in force (um)
    std::uint64_t seq;
  };
  cv::Matx22d J;
  std::vector<Sample> frames;
};

/// Calibrates the response: a frame at the start shift, one shifted along x, one along y, one
/// back at the start; the drift during them is interpolated between the first and last.
core::Result<ShiftResponse> calibrate_shift_response(DriftRig& rig) {
  const double step_px = rig.o.calibration_step_px;
  const double a_um = step_px * rig.pixel_um;
  ShiftResponse out;
  auto& cal = out.frames;
  const double steps[4][2] = {{0, 0}, {a_um, 0}, {0, a_um}, {0, 0}};
  std::uint64_t seq = rig.ref.frame->header.sequence;
  for (const auto& st : steps) {
    if (auto e = rig.shift.command(st[0], st[1], seq)) return e;
    auto f = rig.next_fresh();
    if (!f) return f.error();
    const vision::Registration r = rig.ref.engine.register_frame((*f)->image);
    if (!r.ok || r.confidence < rig.o.min_conf) {
      (void)rig.shift.command(0, 0, seq);
      return Error(
          Errc::failed_precondition,
          fmt::format("beam-shift calibration failed: frame {} with a shift of ({:.4f}, {:.4f}) um "
                      "could not be registered ({})",
                      (*f)->header.sequence, rig.shift.applied_um()[0], rig.shift.applied_um()[1],
                      r.reason.empty() ? "low confidence" : r.reason));
    }
    if ((*f)->header.sequence > seq) rig.shift.observe_latency((*f)->header.sequence - seq);
    seq = (*f)->header.sequence;
    const cv::Vec2d s = rig.shift.applied_um();
    cal.push_back({mid_scan_s(**f) - rig.t_ref, r.dx_px, r.dy_px, s[0], s[1], seq});
  }
  auto drift_at = [&](double t) {
    const double w = (t - cal[0].t) / std::max(1e-9, cal[3].t - cal[0].t);
    return cv::Vec2d(cal[0].rx + w * (cal[3].rx - cal[0].rx),
                     cal[0].ry + w * (cal[3].ry - cal[0].ry));
  };
  const cv::Vec2d dxr = (cv::Vec2d(cal[1].rx, cal[1].ry) - drift_at(cal[1].t)) * (1.0 / cal[1].sx);
  const cv::Vec2d dyr = (cv::Vec2d(cal[2].rx, cal[2].ry) - drift_at(cal[2].t)) * (1.0 / cal[2].sy);
  const cv::Matx22d Jm(dxr[0], dyr[0], dxr[1], dyr[1]);
  // Sanity: each axis moves the image by about the step (a shift of one pixel size is one px).
  const double gx = std::hypot(dxr[0], dxr[1]) * rig.pixel_um,
               gy = std::hypot(dyr[0], dyr[1]) * rig.pixel_um;
  const double det = cv::determinant(Jm) * rig.pixel_um * rig.pixel_um;
  if (!(gx > 0.5 && gx < 2 && gy > 0.5 && gy < 2 && std::abs(det) > 0.25)) {
    (void)rig.shift.command(0, 0, seq);
    return Error(Errc::failed_precondition,
                 fmt::format("beam-shift calibration failed: a {:.2f} px step moved the image "
                             "by {:.2f} px along x and {:.2f} px along y "
                             "(expected about {:.2f}; the beam shift does not move the image "
                             "as a scan offset should)",
                             step_px, gx * step_px, gy * step_px, step_px));
  }
  out.J = Jm;
  rig.ctx.result_metric("shift_response_rotation_deg",
                        std::atan2(out.J(1, 0), -out.J(0, 0)) * 180.0 / CV_PI);
  rig.ctx.result_metric("shift_response_scale", 0.5 * (gx + gy));
  return out;
}

/// The compensation loop: every fresh frame registered against the reference, the drift model
/// updated, the trajectory and corrected frames written, and (at the source) the beam shift
/// commanded that cancels the drift predicted for the first frame it can act on.
class CompensationLoop {
 public:
  /// `J`: content displacement (px) per um of beam shift.
  CompensationLoop(DriftRig& rig, cv::Matx22d J)
      : rig_(rig),
        J_(J),
        model_(rig.o.model_window),
        prev_t_(rig.t_ref),
        prev_seq_(rig.ref.frame->header.sequence) {}

  /// Takes the measured response, seeds the model with the drift during the calibration and
  /// holds the field from the first frame of the run on.
  core::Status hold_from(const ShiftResponse& response);
  /// Processes frames until the frame count, the duration or an error; returns the error.
  core::Status run();
  /// The result metrics and the run's outcome.
  core::Status finish(core::Status end);

 private:
  /// The drift of one frame: measured, or predicted where the registration is refused.
  struct Estimate {
    bool ok = false;
    double dx = 0, dy = 0, rot = 0, conf = 0;
    std::string refusal;  ///< why the registration was refused
  };
  Estimate estimate(const core::Frame& fr, double t);
  /// Records, corrects, reports and (at the source) cancels the drift of a frame that passed.
  core::Status compensate(const core::Frame& fr, double t, Progress& pr);
  /// Writes the drift-corrected frame when it is due; returns its index (0: none written).
  std::int64_t save_corrected(const core::Frame& fr, const Estimate& e, double res_x, double res_y);

  DriftRig& rig_;
  cv::Matx22d J_;
  vision::LinearDriftModel model_;
  double frame_period_ = 0;  // scan time per frame sequence number
  double prev_t_;            // the last frame's mid-scan
  std::uint64_t prev_seq_;
  std::ofstream csv_;
  std::int64_t seen_ = 0, rejected_ = 0, refused_ = 0, estimated_ = 0;
  double conf_sum_ = 0, last_t_ = 0;
};

core::Status CompensationLoop::hold_from(const ShiftResponse& response) {
  J_ = response.J;
  const auto& cal = response.frames;
  for (const auto& c : cal) {
    const cv::Vec2d d = cv::Vec2d(c.rx, c.ry) - J_ * cv::Vec2d(c.sx, c.sy);
    model_.add({c.t, d[0], d[1], 0, 1});
  }
  frame_period_ =
      (cal[3].t - cal[0].t) / double(std::max<std::uint64_t>(1, cal[3].seq - cal[0].seq));
  const auto pd = model_.predict(cal[3].t + double(rig_.shift.latency_frames()) * frame_period_);
  const cv::Vec2d s_um = J_.inv() * cv::Vec2d(-pd.dx_px, -pd.dy_px);
  if (auto e = rig_.shift.command(s_um[0], s_um[1], cal[3].seq)) return e;
  prev_t_ = rig_.t_ref + cal[3].t;
  prev_seq_ = cal[3].seq;
  return {};
}

core::Status CompensationLoop::run() {
  const DriftOptions& o = rig_.o;
  csv_.open(rig_.ctx.run_dir().path() / "trajectory.csv");
  csv_ << "frame_sequence,t_s,dx_px,dy_px,rotation_deg,confidence,estimated,residual_dx_px,"
          "residual_dy_px,"
          "beam_shift_x_um,beam_shift_y_um\n";
  while (o.frames == 0 || seen_ < o.frames) {
    auto f = rig_.next_fresh();
    if (!f) return f.error();
    const core::Frame& fr = **f;
    const double t = mid_scan_s(fr) - rig_.t_ref;
    if (!std::isnan(o.duration_s) && t > o.duration_s) break;
    ++seen_;
    // Scan time per frame sequence number (the frames between commands are skipped).
    if (fr.header.sequence > prev_seq_)
      frame_period_ = (mid_scan_s(fr) - prev_t_) / double(fr.header.sequence - prev_seq_);
    prev_t_ = mid_scan_s(fr);
    prev_seq_ = fr.header.sequence;
    // Observed latency from the frame a command was computed from to the frame that shows it
    // (includes the frames the loop falls behind by); the next command predicts that far.
    const std::uint64_t command_seq = rig_.shift.command_seq();
    if (o.at_source && command_seq > 0 && fr.header.sequence > command_seq)
      rig_.shift.observe_latency(fr.header.sequence - command_seq);
    Progress pr;
    pr.iteration = static_cast<std::uint32_t>(seen_);
    pr.frame_sequence = fr.header.sequence;
    pr.fraction = o.frames > 0 ? double(seen_) / double(o.frames) : -1;
    const QualityVerdict v = rig_.ctx.quality(fr);
    if (!v.passed) {
      ++rejected_;
      pr.message = "skipped: " + v.reason;
      rig_.ctx.progress(pr);
      continue;
    }
    const cv::Mat& ref = rig_.ref.frame->image;
    if (fr.image.size() != ref.size()) {
      return Error(Errc::failed_precondition,
                   fmt::format("frame size changed from {}x{} to {}x{} during the run", ref.cols,
                               ref.rows, fr.image.cols, fr.image.rows));
    }
    if (auto e = compensate(fr, t, pr)) return e;
  }
  return {};
}

CompensationLoop::Estimate CompensationLoop::estimate(const core::Frame& fr, double t) {
  const vision::Registration r = rig_.ref.engine.register_frame(fr.image);
  Estimate e;
  e.ok = r.ok && r.confidence >= rig_.o.min_conf;
  if (e.ok) {
    // Total drift = the residual in the image minus what the beam shift in force adds.
    const cv::Vec2d d = cv::Vec2d(r.dx_px, r.dy_px) - J_ * rig_.shift.applied_um();
    e.dx = d[0];
    e.dy = d[1];
    e.rot = r.rotation_deg;
    e.conf = r.confidence;
    model_.add({t, e.dx, e.dy, e.rot, std::max(1e-3, r.confidence)});
    ++estimated_;
    conf_sum_ += r.confidence;
  } else {
    ++refused_;
    const auto pd = model_.predict(t);
    e.dx = pd.dx_px;
    e.dy = pd.dy_px;
    e.rot = pd.rotation_deg;
    e.refusal = r.reason.empty() ? "low confidence" : r.reason;
  }
  return e;
}

std::int64_t CompensationLoop::save_corrected(const core::Frame& fr, const Estimate& e,
                                              double res_x, double res_y) {
  if (rig_.o.save_every <= 0 || seen_ % rig_.o.save_every != 0) return 0;
  // Undo the residual motion in the image (eq. 3.21).
  cv::Matx33d H = cv::Matx33d::eye();
  H(0, 2) = res_x;
  H(1, 2) = res_y;
  auto c = vision::correct_drift(fr.image, H);
  core::Frame out{fr.header, c.image};
  const core::Status st = rig_.ctx.save_frame(fmt::format("corrected_{:05d}", seen_), out,
                                              {{"dx_px", e.dx}, {"dy_px", e.dy}});
  return st ? 0 : seen_;
}

core::Status CompensationLoop::compensate(const core::Frame& fr, double t, Progress& pr) {
  const bool at_source = rig_.o.at_source;
  BeamShift& shift = rig_.shift;
  const Estimate e = estimate(fr, t);
  last_t_ = t;
  const cv::Vec2d applied = J_ * shift.applied_um();  // image motion the shift adds, px
  const double res_x = e.dx + applied[0], res_y = e.dy + applied[1];
  csv_ << fmt::format("{},{:.6f},{:.5f},{:.5f},{:.5f},{:.4f},{},{:.5f},{:.5f},{:.5f},{:.5f}\n",
                      fr.header.sequence, t, e.dx, e.dy, e.rot, e.conf, e.ok ? 1 : 0, res_x, res_y,
                      shift.x_um(), shift.y_um());
  const std::int64_t saved_corrected = save_corrected(fr, e, res_x, res_y);
  // Cancel at the source: move the scan by the drift predicted for the mid-scan time of the
  // first frame the command can act on (the command latency is measured on every command).
  if (at_source && model_.size() > 0) {
    const auto pd =
        model_.predict(t + double(shift.latency_frames()) * std::max(0.0, frame_period_));
    const cv::Vec2d s_um = J_.inv() * cv::Vec2d(-pd.dx_px, -pd.dy_px);
    if (auto err = shift.command(s_um[0], s_um[1], fr.header.sequence)) return err;
  }
  pr.metrics = {{"t_s", t},
                {"dx_px", e.dx},
                {"dy_px", e.dy},
                {"rotation_deg", e.rot},
                {"confidence", e.conf},
                {"estimated", e.ok ? 1.0 : 0.0},
                {"residual_dx_px", res_x},
                {"residual_dy_px", res_y}};
  // Watchers get the correction of every frame (warp frame frame_sequence by -residual) and
  // the name of the corrected frame written to the run directory, if any.
  if (saved_corrected > 0) pr.metrics["corrected_frame"] = static_cast<double>(saved_corrected);
  if (at_source) {
    pr.metrics["beam_shift_x_um"] = shift.x_um();
    pr.metrics["beam_shift_y_um"] = shift.y_um();
  }
  pr.message =
      e.ok ? fmt::format("t {:.2f} s: drift ({:.3f}, {:.3f}) px", t, e.dx, e.dy)
           : fmt::format("t {:.2f} s: registration refused ({}), predicted ({:.3f}, {:.3f}) px", t,
                         e.refusal, e.dx, e.dy);
  rig_.ctx.progress(pr);
  return {};
}

core::Status CompensationLoop::finish(core::Status end) {
  const DriftOptions& o = rig_.o;
  TaskContext& ctx = rig_.ctx;
  csv_.close();
  if (o.at_source && o.restore_beam_shift) rig_.shift.restore();
  const auto pd = model_.predict(last_t_);
  ctx.result_metric("frames", static_cast<double>(seen_));
  ctx.result_metric("estimated", static_cast<double>(estimated_));
  ctx.result_metric("refused", static_cast<double>(refused_));
  ctx.result_metric("rejected_by_gate", static_cast<double>(rejected_));
  ctx.result_metric("rejected_for_reference", static_cast<double>(rig_.ref.rejected));
  ctx.result_metric("duration_s", last_t_);
  ctx.result_metric("dx_px", pd.dx_px);
  ctx.result_metric("dy_px", pd.dy_px);
  ctx.result_metric("vx_px_per_s", pd.vx_px_per_s);
  ctx.result_metric("vy_px_per_s", pd.vy_px_per_s);
  ctx.result_metric("pixel_size_nm", rig_.ref.frame->header.pixel_size_nm);
  // Scan time of the reference (the trajectory's t_s is relative to it).
  ctx.result_metric("t_ref_s", rig_.t_ref);
  if (estimated_ > 0) ctx.result_metric("confidence_mean", conf_sum_ / double(estimated_));
  if (o.at_source) {
    ctx.result_metric("beam_shift_x_um", rig_.shift.x_um());
    ctx.result_metric("beam_shift_y_um", rig_.shift.y_um());
  }
  ctx.result_info("method", o.method);
  ctx.result_info("trajectory", "trajectory.csv");
  if (auto st = streaming_end(end, o.until_cancelled(), seen_)) return st;
  if (seen_ == 0 || estimated_ > 0) return {};
  return Error(Errc::failed_precondition,
               fmt::format("no frame of {} could be registered ({} rejected by the quality gate, "
                           "{} refused by the registration)",
                           seen_, rejected_, refused_));
}

class DriftCompensation final : public Task {
 public:
  core::Status run(TaskContext& ctx) override {
    auto o = drift_options(ctx.params());
    if (!o) return o.error();
    const auto timeout = o->timeout;
    ctx.plot(
        {"drift", "Drift trajectory", "t_s", {"dx_px", "dy_px"}, "time (s)", "drift (px)", {}});
    ctx.plot({"drift_confidence",
              "Registration confidence",
              "t_s",
              {"confidence"},
              "time (s)",
              "confidence",
              {}});
    auto ref = select_reference(ctx, *o);
    if (!ref) return ref.error();
    (void)ctx.save_frame("reference", *ref->frame);
    // First frame sequence that shows the last command: the image server reports the first frame
    // whose scan starts after it (a frame carries the number and settings it was started with, so
    // the frame in flight at the command keeps an older number).
    std::uint64_t fresh_from = 0;
    // ctx.set_param told the context's fresh-frame gate: its frames start at fresh_from.
    auto next_fresh = [&]() -> core::Result<core::FramePtr> { return ctx.next_frame(timeout); };
    BeamShift shift(ctx, fresh_from);
    const core::FrameHeader& h = ref->frame->header;
    DriftRig rig{ctx, *o, *ref, shift, next_fresh, mid_scan_s(*ref->frame), h.pixel_size_nm * 1e-3};
    // Content displacement (px) per um of beam shift. The scan rotation in the header is only the
    // set one (the lens adds a working-distance dependent rotation), so it is measured.
    CompensationLoop loop(rig, nominal_shift_response(rig.pixel_um, h.scan_rotation_deg));
    if (o->at_source) {
      auto response = calibrate_shift_response(rig);
      if (!response) return response.error();
      if (auto e = loop.hold_from(*response)) return e;
    }
    return loop.finish(loop.run());
  }
};

}  // namespace

core::Status register_drift_tasks(TaskRegistry& reg) {
  // Moves the beam shift when cancel_at_source; the lease keeps focus tasks out.
  return reg.add(task_info<DriftCompensation>(
      "drift-compensation",
      "estimate drift on every frame against a reference, predict it and optionally cancel it by "
      "beam shift",
      TaskAccess::moves_hardware,
      {integer_param("frames", 50, 0, 100000000, "",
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
       integer_param("timeout_ms", 5000, 10, 600000, "ms", "longest wait for a frame")}));
}

}  // namespace semservo::tasks
