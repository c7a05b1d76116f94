#pragma once
/// Bounded per-consumer frame queue with a policy and a dropped-frames counter.
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <mutex>
#include <optional>

#include "semservo/core/frame.hpp"

namespace semservo::core {

enum class QueuePolicy { drop_oldest, block };

/// Thread safety: all members are safe to call from several threads.
class FrameQueue {
 public:
  explicit FrameQueue(std::size_t capacity, QueuePolicy policy = QueuePolicy::drop_oldest);

  /// Push a frame. drop_oldest never blocks; block waits for room unless closed.
  void push(FramePtr f);
  /// Pop the oldest frame, waiting up to `timeout`; nullopt on timeout or when closed and empty.
  std::optional<FramePtr> pop(std::chrono::milliseconds timeout);
  /// Drop everything queued; returns how many frames were discarded.
  std::size_t clear();
  void close();
  bool closed() const;
  std::size_t size() const;
  std::size_t capacity() const { return capacity_; }
  std::uint64_t dropped() const;

 private:
  const std::size_t capacity_;
  const QueuePolicy policy_;
  mutable std::mutex m_;
  std::condition_variable not_empty_, not_full_;
  std::deque<FramePtr> q_;
  std::uint64_t dropped_ = 0;
  bool closed_ = false;
};

}  // namespace semservo::core
