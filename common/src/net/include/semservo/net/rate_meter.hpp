#pragma once
/// Frame-rate estimate over a sliding window of arrival times.
#include <chrono>
#include <deque>
#include <mutex>

namespace semservo::net {

/// Thread safety: all members are safe to call from several threads.
class RateMeter {
 public:
  explicit RateMeter(std::chrono::milliseconds window = std::chrono::milliseconds(2000))
      : window_(window) {}
  void tick(std::chrono::steady_clock::time_point t = std::chrono::steady_clock::now()) {
    std::lock_guard lk(m_);
    times_.push_back(t);
    trim(t);
  }
  /// Events per second over the window (0 with fewer than two events).
  double rate_hz(
      std::chrono::steady_clock::time_point now = std::chrono::steady_clock::now()) const {
    std::lock_guard lk(m_);
    trim(now);
    if (times_.size() < 2) return 0.0;
    const double span = std::chrono::duration<double>(times_.back() - times_.front()).count();
    return span > 0 ? (times_.size() - 1) / span : 0.0;
  }

 private:
  void trim(std::chrono::steady_clock::time_point now) const {
    while (!times_.empty() && now - times_.front() > window_) times_.pop_front();
  }
  std::chrono::milliseconds window_;
  mutable std::mutex m_;
  mutable std::deque<std::chrono::steady_clock::time_point> times_;
};

}  // namespace semservo::net
