#pragma once
/// The one rule for which frame a control loop may act on after it changed something: a frame
/// newer than the last one handed out, scanned with the settings of the last parameter change
/// and, after a move, scanned after the move plus the settle time. Used by TaskContext's
/// next_frame (parameter changes), the servo rig (stage moves) and drift compensation.
#include <chrono>
#include <cstdint>
#include <functional>
#include <stop_token>
#include <string>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"

namespace semservo::tasks {

class FrameSource;
struct ParamChange;

/// Hands out fresh frames from a FrameSource. Thread safety: one task thread only.
class FreshFrameGate {
 public:
  struct Options {
    /// After a move, a frame must start its scan this long (on the frames' own clock) after the
    /// end of the newest frame of the moment of the move, the earliest the move can have been.
    std::chrono::nanoseconds settle{0};
    /// Frames in a row repeating an earlier scan (a frozen stream: its scan started no later
    /// than the last frame handed out) before the wait ends as frozen; 0: repeats not checked.
    std::uint64_t max_repeated = 0;
  };

  explicit FreshFrameGate(FrameSource* source = nullptr) : FreshFrameGate(source, Options{}) {}
  FreshFrameGate(FrameSource* source, Options options) : source_(source), options_(options) {}

  /// A command that moves the image was just sent: the frame being scanned during it is
  /// unusable, the next one whose sequence is past it is the first that can be fresh, and it
  /// must have started its scan after the newest frame of this moment (which started no earlier
  /// than the last frame handed out) and after the settle time. That newest frame, if it is past
  /// the last one handed out and started no later, is a repeat already.
  void mark_moved();
  /// A SEM parameter change confirmed by the image server: only frames from its first effective
  /// frame on, with its settings generation or newer, are fresh.
  void mark_param(const ParamChange& change);

  /// The next fresh frame within `timeout`. A stop requested on `stop` (the run's
  /// CancelToken::token()) ends the wait at once, and `check` (cancel) then returns its status.
  /// Errors: timeout when no fresh frame came, with frozen() true and code unavailable when
  /// repeats of an earlier scan ended the wait, and the source's own error when the image server
  /// is gone.
  core::Result<core::FramePtr> next(std::chrono::milliseconds timeout,
                                    const std::function<core::Status()>& check,
                                    std::stop_token stop = {});

  /// The last next() ended on a frozen stream.
  bool frozen() const { return frozen_; }

 private:
  /// Frame `f` arrived past after_sequence_: true when it repeats an earlier scan (counted).
  bool repeats_earlier_scan(const core::FrameHeader& h);
  bool scanned_before_settled(const core::FrameHeader& h) const {
    return has_settle_floor_ && h.scan_start_ns < settle_floor_ns_;
  }
  void raise_floor(const core::FrameHeader& h);
  core::Error frozen_error(const std::string& what);

  FrameSource* source_ = nullptr;
  Options options_;
  std::uint64_t after_sequence_ = 0;  ///< frames up to this one are not fresh
  std::uint64_t min_generation_ = 0;  ///< settings generation a fresh frame must have
  /// A fresh frame must have started its scan after floor_scan_start_ns_, the scan start of
  /// frame #floor_sequence_ (the last frame handed out or the newest at a move, whichever is
  /// later); has_floor_ is false until a frame was seen (a virtual-clock scan may start at 0).
  bool has_floor_ = false;
  std::uint64_t floor_sequence_ = 0;
  std::int64_t floor_scan_start_ns_ = 0;
  /// After a move: a fresh frame starts its scan no earlier than this (the settle time after the
  /// end of the newest frame at the move).
  bool has_settle_floor_ = false;
  std::int64_t settle_floor_ns_ = 0;
  std::uint64_t seen_sequence_ = 0;  ///< newest frame already counted
  std::uint64_t repeated_ = 0;       ///< frames in a row that repeated an earlier scan
  bool frozen_ = false;
};

}  // namespace semservo::tasks
