#pragma once
/// What the dashboard pushes to the browsers: the live image (downscaled JPEG with its SNR and
/// the drift between successive frames), status snapshots once a second, and the running task's
/// progress and result (kept, so a browser that connects late sees the whole run).
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "semservo/core/frame.hpp"

namespace semservo::control_server {
class ImageLink;
}
namespace semservo::v1 {
class Envelope;
}

namespace semservo::dashboard {

/// A frame prepared for the browser: metadata (JSON text) and the JPEG that follows it.
struct FrameMsg {
  std::uint64_t sequence = 0;
  std::string meta;
  std::string jpeg;
};

using TextPtr = std::shared_ptr<const std::string>;
using FramePtr = std::shared_ptr<const FrameMsg>;

/// Downscales so the longest side is at most `max_px` (`scale` says by how much) and maps to
/// 8 bits (min-max stretch for 16-bit frames).
cv::Mat display_image(const cv::Mat& src, int max_px, double& scale);
std::string encode_jpeg(const cv::Mat& img8);

/// What the browser is shown of a frame: display_image of the raw frame or, with `destripe`,
/// of its line offset/gain corrected copy (vision::destripe on the full frame first). Only the
/// picture is corrected: the SNR, drift and every task go on using the raw frame.
struct FrameView {
  cv::Mat img8;
  double scale = 1;
  bool destriped = false;
  double stripe_std = 0;  ///< what the correction removed (grey levels of the frame)
  int rows_corrected = 0;
};
FrameView frame_view(const cv::Mat& frame, int max_px, bool destripe);

/// Where the feed sends what it prepares; called on the feeder thread (text also on the task
/// runner's thread), so the callbacks hand over to the network thread themselves.
struct FeedSinks {
  std::function<bool()> watched;           ///< any browser connected?
  std::function<nlohmann::json()> status;  ///< the status snapshot
  /// keep_all false: a status snapshot, which supersedes the ones still queued.
  std::function<void(TextPtr, bool keep_all)> text;
  std::function<void(FramePtr)> frame;
};

/// Thread safety: start/stop from one thread; on_task_event, wake and snapshot from any.
class LiveFeed {
 public:
  LiveFeed(control_server::ImageLink& link, double max_fps, int max_image_px, FeedSinks sinks);
  ~LiveFeed();
  LiveFeed(const LiveFeed&) = delete;
  LiveFeed& operator=(const LiveFeed&) = delete;

  void start();
  void stop();
  /// A browser connected: stop waiting for one.
  void wake();
  /// A task runner event; progress and results go to the browsers and into the run's history.
  void on_task_event(const v1::Envelope& e);

  /// What a browser that connects now is sent first: the run's history and the latest frame.
  struct Snapshot {
    std::vector<TextPtr> history;
    FramePtr frame;
  };
  Snapshot snapshot();

 private:
  /// Drift between successive displayed images and its running total.
  struct Drift;
  void run();
  bool wait_or_stop(std::chrono::milliseconds d);
  FramePtr prepare(const core::Frame& frame, Drift& drift);

  control_server::ImageLink& link_;
  const double max_fps_;
  const int max_image_px_;
  FeedSinks sinks_;

  std::mutex m_;  // latest frame, history
  FramePtr latest_frame_;
  std::string history_run_;
  std::deque<TextPtr> history_;

  std::thread thread_;
  std::mutex stop_m_;
  std::condition_variable stop_cv_;
  bool stop_ = false;
  std::deque<std::chrono::steady_clock::time_point> sent_;  // for the measured update rate
};

}  // namespace semservo::dashboard
