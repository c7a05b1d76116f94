#include "semservo/tasks/fresh_frame_gate.hpp"

#include <algorithm>

#include <fmt/format.h>

#include "semservo/tasks/task.hpp"

namespace semservo::tasks {

using core::Errc;
using core::Error;

void FreshFrameGate::mark_moved() {
  auto latest = source_->latest();
  after_sequence_ = latest ? latest->header.sequence + 1 : 0;
  // Frames the image server started before the move may still be on their way (a virtual-clock
  // server scans ahead of a loaded control server): its next frame number, asked now, is the
  // first frame surely scanned after the move.
  if (const std::uint64_t next = source_->next_scan_sequence(); next > 0)
    after_sequence_ = std::max(after_sequence_, next - 1);
  if (!latest) return;
  const auto& h = latest->header;
  has_settle_floor_ = true;
  settle_floor_ns_ = h.scan_end_ns + options_.settle.count();
  if (options_.max_repeated == 0) return;
  if (h.sequence > seen_sequence_) {
    seen_sequence_ = h.sequence;
    if (has_floor_ && h.scan_start_ns <= floor_scan_start_ns_) ++repeated_;
  }
  if (!has_floor_ || h.scan_start_ns > floor_scan_start_ns_) raise_floor(h);
}

void FreshFrameGate::mark_param(const ParamChange& change) {
  if (change.effective_from_sequence > 0)
    after_sequence_ = std::max(after_sequence_, change.effective_from_sequence - 1);
  min_generation_ = std::max(min_generation_, change.settings_generation);
}

core::Result<core::FramePtr> FreshFrameGate::next(std::chrono::milliseconds timeout,
                                                  const std::function<core::Status()>& check,
                                                  std::stop_token stop) {
  frozen_ = false;
  const bool detect = options_.max_repeated > 0;
  const std::uint64_t first_after = after_sequence_;
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    if (auto st = check()) return st;
    if (detect && repeated_ >= options_.max_repeated)
      return frozen_error(fmt::format("{} frames in a row", repeated_));
    const auto now = std::chrono::steady_clock::now();
    if (now >= deadline) {
      if (repeated_ > 0) {
        return frozen_error(
            fmt::format("no fresh frame within {} ms, {} frame(s)", timeout.count(), repeated_));
      }
      return Error(Errc::timeout, fmt::format("no new frame within {} ms (after frame {})",
                                              timeout.count(), first_after));
    }
    // The wait wakes on a stop request; check() then returns the cancel.
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now) +
                      std::chrono::milliseconds(1);
    auto f = source_->wait_frame(after_sequence_, min_generation_, left, stop);
    if (!f) {
      if (f.error().code == make_error_code(Errc::timeout)) continue;
      return f;
    }
    const auto& h = (*f)->header;
    if (h.sequence <= after_sequence_) continue;
    after_sequence_ = h.sequence;
    if (detect && repeats_earlier_scan(h)) continue;
    // A new scan, but it started while the stage was still settling: skip it.
    const bool settling = scanned_before_settled(h);
    if (detect) {
      raise_floor(h);
      repeated_ = 0;
    }
    if (settling) continue;
    return f;
  }
}

bool FreshFrameGate::repeats_earlier_scan(const core::FrameHeader& h) {
  if (!has_floor_ || h.scan_start_ns > floor_scan_start_ns_) return false;
  seen_sequence_ = std::max(seen_sequence_, h.sequence);
  ++repeated_;
  return true;
}

void FreshFrameGate::raise_floor(const core::FrameHeader& h) {
  has_floor_ = true;
  floor_sequence_ = h.sequence;
  floor_scan_start_ns_ = h.scan_start_ns;
  seen_sequence_ = std::max(seen_sequence_, h.sequence);
}

core::Error FreshFrameGate::frozen_error(const std::string& what) {
  frozen_ = true;
  return Error(Errc::unavailable,
               fmt::format("frozen image stream: {} after #{} repeated an earlier scan (none "
                           "started after its scan at {} ns)",
                           what, floor_sequence_, floor_scan_start_ns_));
}

}  // namespace semservo::tasks
