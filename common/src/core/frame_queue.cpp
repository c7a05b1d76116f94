#include "semservo/core/frame_queue.hpp"

#include <stdexcept>

namespace semservo::core {

FrameQueue::FrameQueue(std::size_t capacity, QueuePolicy policy)
    : capacity_(capacity), policy_(policy) {
  if (capacity == 0) throw std::invalid_argument("FrameQueue: capacity must be at least 1");
}

void FrameQueue::push(FramePtr f) {
  std::unique_lock lk(m_);
  if (closed_) return;
  if (policy_ == QueuePolicy::block) {
    not_full_.wait(lk, [&] { return closed_ || q_.size() < capacity_; });
    if (closed_) return;
  } else {
    while (q_.size() >= capacity_) {
      q_.pop_front();
      ++dropped_;
    }
  }
  q_.push_back(std::move(f));
  not_empty_.notify_one();
}

std::optional<FramePtr> FrameQueue::pop(std::chrono::milliseconds timeout) {
  std::unique_lock lk(m_);
  if (!not_empty_.wait_for(lk, timeout, [&] { return closed_ || !q_.empty(); }))
    return std::nullopt;
  if (q_.empty()) return std::nullopt;
  FramePtr f = std::move(q_.front());
  q_.pop_front();
  not_full_.notify_one();
  return f;
}

std::size_t FrameQueue::clear() {
  std::lock_guard lk(m_);
  const std::size_t n = q_.size();
  q_.clear();
  not_full_.notify_all();
  return n;
}

void FrameQueue::close() {
  std::lock_guard lk(m_);
  closed_ = true;
  not_empty_.notify_all();
  not_full_.notify_all();
}

bool FrameQueue::closed() const {
  std::lock_guard lk(m_);
  return closed_;
}

std::size_t FrameQueue::size() const {
  std::lock_guard lk(m_);
  return q_.size();
}

std::uint64_t FrameQueue::dropped() const {
  std::lock_guard lk(m_);
  return dropped_;
}

}  // namespace semservo::core
