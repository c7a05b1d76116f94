#pragma once
/// Clocks: the steady clock for real time, a virtual clock for deterministic simulation.
#include <atomic>
#include <chrono>
#include <cstdint>

namespace semservo::core {

/// Source of "now" in nanoseconds. Thread safety: implementations are safe to call concurrently.
class Clock {
 public:
  virtual ~Clock() = default;
  virtual std::int64_t now_ns() const = 0;
};

/// Wall time (system clock), so two processes on one host agree.
class SystemClock final : public Clock {
 public:
  std::int64_t now_ns() const override {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
  }
};

/// Deterministic clock advanced explicitly by the simulation. Thread safety: atomic.
class VirtualClock final : public Clock {
 public:
  explicit VirtualClock(std::int64_t start_ns = 0) : t_ns_(start_ns) {}
  std::int64_t now_ns() const override { return t_ns_.load(std::memory_order_acquire); }
  void advance_ns(std::int64_t dt_ns) { t_ns_.fetch_add(dt_ns, std::memory_order_acq_rel); }
  void set_ns(std::int64_t t_ns) { t_ns_.store(t_ns, std::memory_order_release); }

 private:
  std::atomic<std::int64_t> t_ns_;
};

}  // namespace semservo::core
