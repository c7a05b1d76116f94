#include "scan_timeline.hpp"

namespace semservo::sim {

ScanTimeline::ScanTimeline(const SemSettings& s, double pixel_dead_ns, double line_dead_ns,
                           std::int64_t start_ns)
    : t0_(start_ns),
      lines_(s.out_h()),
      n_fp_(static_cast<int>(s.frame_repeat)),
      n_lp_(static_cast<int>(s.line_repeat)) {
  const int W = s.out_w(), H = lines_;
  line_ns_ = W * s.line_repeat * (s.dwell_ns + pixel_dead_ns) + line_dead_ns;
  frame_ns_ =
      s.frame_repeat * (static_cast<double>(H) * W * s.line_repeat * (s.dwell_ns + pixel_dead_ns) +
                        (H - 1) * line_dead_ns);
  t_end_ = t0_ + static_cast<std::int64_t>(frame_ns_);
  pass_frame_ns_ = frame_ns_ / n_fp_;
  pixel_ns_ = s.dwell_ns + pixel_dead_ns;
  pass_line_ns_ = W * pixel_ns_;
}

std::int64_t ScanTimeline::pass_time(int fp, int j, int lp) const {
  return t0_ + static_cast<std::int64_t>(fp * pass_frame_ns_ + j * line_ns_ + lp * pass_line_ns_);
}

}  // namespace semservo::sim
