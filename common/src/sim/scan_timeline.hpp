#pragma once
/// Internal to semservo::sim: when each line of a frame is scanned (thesis eq. 2.2), so that
/// drift, stage and manipulator motion are sampled at the line's own time.
#include <cstdint>
#include <vector>

#include "render_job.hpp"

namespace semservo::sim {

/// The time of every line pass of a frame. A frame of N x M samples (the stepped scan) takes
/// t_M = N t_p M + (M - 1) t_ld (eq. 2.2 at n = M), repeated frame_repeat times. Averaging
/// passes: frame_repeat scans the whole frame r_f times (a pass every T / r_f) and line_repeat
/// scans each line r_l times in a row (a pass every N (t_D + t_d)); each pass is rendered at its
/// own time with 1 / (r_l r_f) of the dose, so drift accrues over the passes.
class ScanTimeline {
 public:
  ScanTimeline() = default;
  ScanTimeline(const SemSettings& s, double pixel_dead_ns, double line_dead_ns,
               std::int64_t start_ns);

  std::int64_t start_ns() const { return t0_; }
  std::int64_t end_ns() const { return t_end_; }
  double frame_ns() const { return frame_ns_; }
  int lines() const { return lines_; }
  int frame_passes() const { return n_fp_; }
  int line_passes() const { return n_lp_; }
  int passes() const { return n_fp_ * n_lp_; }

  /// One pixel's share of a line pass, t_D + t_d (eq. 2.2): pixel i of a pass is scanned at
  /// pass_time + i pixel_ns.
  double pixel_ns() const { return pixel_ns_; }

  /// Scan time of line j's pass lp within frame pass fp.
  std::int64_t pass_time(int fp, int j, int lp) const;

  /// Appends the line state, `at(t_ns)`, of every pass of lines [ja, jb) of frame pass fp in
  /// scan order: line j's pass lp lands at (j - ja) * line_passes() + lp.
  template <class At>
  void sample(int fp, int ja, int jb, At&& at, std::vector<LineState>& out) const {
    for (int j = ja; j < jb; ++j)
      for (int lp = 0; lp < n_lp_; ++lp) out.push_back(at(pass_time(fp, j, lp)));
  }

 private:
  std::int64_t t0_ = 0, t_end_ = 0;
  double line_ns_ = 0, frame_ns_ = 0, pass_frame_ns_ = 0, pass_line_ns_ = 0, pixel_ns_ = 0;
  int lines_ = 0, n_fp_ = 1, n_lp_ = 1;
};

}  // namespace semservo::sim
