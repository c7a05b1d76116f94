#pragma once
/// Internal to semservo::sim: the SE detector of one frame, from noise-free line signals to the
/// delivered pixels.
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "render_job.hpp"
#include "semservo/sim/random.hpp"

namespace semservo::sim {

/// Shot noise of the electrons each pass collects plus Gaussian detector noise, the passes
/// averaged, then gain and offset (contrast, brightness), clipping and quantisation to the bit
/// depth. Measures the truth's SNR of the image delivered: the noise-free pixel (clipped and
/// quantised the same way) against the delivered pixel minus it.
class Detector {
 public:
  /// `frame_passes` x `line_passes` passes of each line of a frame of `job`.
  Detector(const RenderJob& job, int frame_passes, int line_passes);
  /// One pass of line j: the noise-free signal clean[0, width) in, the pass's signal and
  /// measurement added to the line's sums (the first line pass of a frame pass starts them).
  void measure_pass(const float* clean, int j, int fp, int lp);
  /// After line j's last line pass in frame pass fp: on the last frame pass, writes the average
  /// of the passes into row j of `image` (CV_8UC1 or CV_16UC1 as the bit depth).
  void end_line(int j, int fp, cv::Mat& image);
  /// 10 log10(var(clean) / var(image - clean)) over the rows delivered; 300 without noise.
  double snr_db() const;

 private:
  void deliver_row(void* row);

  const RenderJob& job_;
  const FastNormal& fast_normal_;
  const SmallPoisson& small_poisson_;
  int W_, n_fp_, n_lp_, bits_;
  float inv_pass_, fn_ref_, inv_ref_, fgain_, foff_, fdet_, ffull_;
  bool shot_;
  std::vector<float> line_s_, line_m_;  ///< the line's sums of signal and measurement
  cv::Mat acc_sig_, acc_meas_;          ///< sums over the frame passes (frame_repeat > 1)
  double sum_c_ = 0, sum_c2_ = 0, sum_n_ = 0, sum_n2_ = 0;
  std::size_t n_ = 0;
};

}  // namespace semservo::sim
