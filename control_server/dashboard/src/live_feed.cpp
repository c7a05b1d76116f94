#include "semservo/dashboard/live_feed.hpp"

#include <algorithm>

#include <spdlog/spdlog.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/control_server/image_link.hpp"
#include "semservo/dashboard/http_util.hpp"
#include "semservo/v1/envelope.pb.h"
#include "semservo/vision/destripe.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::dashboard {

using json = nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {
constexpr std::size_t kMaxHistory = 4000;
}  // namespace

cv::Mat display_image(const cv::Mat& src, int max_px, double& scale) {
  scale = std::min(1.0, static_cast<double>(max_px) / std::max(src.cols, src.rows));
  cv::Mat small;
  if (scale < 1.0) {
    cv::resize(src, small, cv::Size(), scale, scale, cv::INTER_AREA);
  } else {
    small = src;
  }
  if (small.depth() == CV_8U) return small;
  cv::Mat out;
  cv::normalize(small, out, 0, 255, cv::NORM_MINMAX, CV_8U);
  return out;
}

FrameView frame_view(const cv::Mat& frame, int max_px, bool destripe) {
  FrameView v;
  if (!destripe) {
    v.img8 = display_image(frame, max_px, v.scale);
    return v;
  }
  const auto d = vision::destripe(frame);
  v.img8 = display_image(d.image, max_px, v.scale);
  v.destriped = true;
  v.stripe_std = d.stripe_std;
  v.rows_corrected = d.rows_corrected;
  return v;
}

std::string encode_jpeg(const cv::Mat& img8) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", img8, buf, {cv::IMWRITE_JPEG_QUALITY, 80});
  return std::string(buf.begin(), buf.end());
}

struct LiveFeed::Drift {
  vision::PhaseCorrelator pc;
  cv::Mat prev;
  double total_dx_nm = 0, total_dy_nm = 0;

  /// The shift of `small` (scaled by `scale` from frames of `px_nm`) against the previous one.
  json step(const cv::Mat& small, double scale, double px_nm) {
    json shift = {{"ok", false}};
    if (!prev.empty() && prev.size() == small.size()) {
      auto reg = pc.estimate(prev, small);
      if (reg.ok) {
        const double dx = reg.dx_px / scale, dy = reg.dy_px / scale;
        total_dx_nm += dx * px_nm;
        total_dy_nm += dy * px_nm;
        shift = {{"ok", true},
                 {"dx_px", dx},
                 {"dy_px", dy},
                 {"dx_nm", dx * px_nm},
                 {"dy_nm", dy * px_nm}};
      } else {
        shift["reason"] = reg.reason;
      }
    } else {
      total_dx_nm = total_dy_nm = 0;
    }
    prev = small.clone();
    return shift;
  }
};

LiveFeed::LiveFeed(control_server::ImageLink& link, double max_fps, int max_image_px,
                   FeedSinks sinks)
    : link_(link), max_fps_(max_fps), max_image_px_(max_image_px), sinks_(std::move(sinks)) {}

LiveFeed::~LiveFeed() { stop(); }

void LiveFeed::start() {
  if (!thread_.joinable()) thread_ = std::thread([this] { run(); });
}

void LiveFeed::stop() {
  {
    std::lock_guard l(stop_m_);
    stop_ = true;
  }
  stop_cv_.notify_all();
  if (thread_.joinable()) thread_.join();
}

void LiveFeed::wake() { stop_cv_.notify_all(); }

bool LiveFeed::wait_or_stop(std::chrono::milliseconds d) {
  std::unique_lock l(stop_m_);
  return stop_cv_.wait_for(l, d, [&] { return stop_; });
}

FramePtr LiveFeed::prepare(const core::Frame& frame, Drift& drift) {
  const auto t0 = Clock::now();
  double scale = 1;
  cv::Mat small = display_image(frame.image, max_image_px_, scale);
  json meta = {{"type", "frame"},
               {"seq", frame.header.sequence},
               {"width", small.cols},
               {"height", small.rows},
               {"src_width", frame.header.width},
               {"src_height", frame.header.height},
               {"bit_depth", frame.header.bit_depth},
               {"pixel_size_nm", frame.header.pixel_size_nm},
               {"magnification", frame.header.magnification},
               {"focus_step", frame.header.focus_step}};
  auto snr = vision::estimate_snr(frame.image);
  meta["snr_db"] = snr.snr_db;
  meta["snr_method"] = snr.method;
  // The noise's structure (0 when the estimator does not measure it).
  meta["noise"] = {{"white_noise_std", snr.white_noise_std},
                   {"line_noise_fraction", snr.line_noise_fraction},
                   {"scan_correlation", snr.scan_correlation},
                   {"jitter_px", snr.jitter_px}};
  meta["shift"] = drift.step(small, scale, frame.header.pixel_size_nm);
  meta["drift_total_nm"] = {drift.total_dx_nm, drift.total_dy_nm};
  sent_.push_back(Clock::now());
  while (sent_.size() > 1 && sent_.front() < sent_.back() - std::chrono::seconds(5))
    sent_.pop_front();
  const double span = std::chrono::duration<double>(sent_.back() - sent_.front()).count();
  meta["update_hz"] = span > 0 ? (sent_.size() - 1) / span : 0.0;
  meta["link_hz"] = link_.stats().frame_rate_hz;
  auto msg = std::make_shared<FrameMsg>();
  msg->sequence = frame.header.sequence;
  msg->jpeg = encode_jpeg(small);
  meta["process_ms"] = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  msg->meta = meta.dump();
  return msg;
}

void LiveFeed::run() {
  Drift drift;
  std::uint64_t last_seq = 0;
  auto next_status = Clock::now();
  const auto period = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(1.0 / std::max(0.1, max_fps_)));
  while (!wait_or_stop(std::chrono::milliseconds(0))) {
    const auto now = Clock::now();
    const bool wanted = sinks_.watched();
    if (wanted && now >= next_status) {
      next_status = now + std::chrono::seconds(1);
      sinks_.text(std::make_shared<const std::string>(
                      json{{"type", "status"}, {"data", sinks_.status()}}.dump()),
                  false);
    }
    if (!wanted) {
      wait_or_stop(std::chrono::milliseconds(200));
      continue;
    }
    auto f = link_.wait_for_frame(last_seq, 0, std::chrono::milliseconds(200));
    if (!f) {
      if (f.error().code != core::Errc::timeout) wait_or_stop(std::chrono::milliseconds(200));
      continue;
    }
    const auto& frame = **f;
    last_seq = frame.header.sequence;
    const auto t0 = Clock::now();
    try {
      auto msg = prepare(frame, drift);
      {
        std::lock_guard l(m_);
        latest_frame_ = msg;
      }
      sinks_.frame(msg);
    } catch (const std::exception& e) {
      spdlog::warn("dashboard: frame #{}: {}", frame.header.sequence, e.what());
    }
    std::unique_lock l(stop_m_);
    stop_cv_.wait_until(l, t0 + period, [&] { return stop_; });
  }
}

void LiveFeed::on_task_event(const v1::Envelope& e) {
  std::string data;
  std::string run_id;
  if (e.has_task_result()) {
    data = R"({"type":"result","data":)" + proto_json(e.task_result()) + "}";
    run_id = e.task_result().run_id();
  } else if (e.has_task_progress()) {
    data = R"({"type":"progress","data":)" + proto_json(e.task_progress()) + "}";
    run_id = e.task_progress().run_id();
  } else {
    return;
  }
  auto msg = std::make_shared<const std::string>(std::move(data));
  {
    std::lock_guard l(m_);
    if (run_id != history_run_) {
      history_run_ = run_id;
      history_.clear();
    }
    history_.push_back(msg);
    if (history_.size() > kMaxHistory) history_.pop_front();
  }
  sinks_.text(msg, true);
}

LiveFeed::Snapshot LiveFeed::snapshot() {
  std::lock_guard l(m_);
  return {{history_.begin(), history_.end()}, latest_frame_};
}

}  // namespace semservo::dashboard
