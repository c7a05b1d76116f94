#pragma once
/// Internal to semservo::sim: the SE detector of one frame, from noise-free line signals to the
/// delivered pixels.
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "artefacts.hpp"
#include "render_job.hpp"
#include "scan_timeline.hpp"
#include "semservo/sim/random.hpp"
#include "semservo/sim/world.hpp"

namespace semservo::sim {

/// Shot noise of the electrons each pass collects plus Gaussian detector noise, then the scan
/// artefacts of the amplifier chain (per-line gain and offset, mains hum at each pixel's scan
/// time, the detector bandwidth's causal low-pass along the line), the passes averaged, then
/// gain and offset (contrast, brightness), clipping and quantisation to the bit depth.
/// Measures the truth of the image delivered against its noise-free twin (the noise-free pixel,
/// low-passed, clipped and quantised the same way): the SNR and the noise split by source.
class Detector {
 public:
  /// The passes of each line of a frame of `job` scanned over `timeline`, with `artefacts`'
  /// draws; all three must outlive the detector.
  Detector(const RenderJob& job, const ScanTimeline& timeline, const FrameArtefacts& artefacts);
  /// One pass of line j: the noise-free signal clean[0, width) in, the pass's signal and
  /// measurement added to the line's sums (the first line pass of a frame pass starts them).
  void measure_pass(const float* clean, int j, int fp, int lp);
  /// After line j's last line pass in frame pass fp: on the last frame pass, writes the average
  /// of the passes into row j of `image` (CV_8UC1 or CV_16UC1 as the bit depth).
  void end_line(int j, int fp, cv::Mat& image);
  /// 10 log10(var(clean) / var(image - clean)) over the rows delivered; 300 without noise.
  double snr_db() const;
  /// The noise of the rows delivered split by source (Truth::Noise).
  Truth::Noise noise() const;

 private:
  /// The artefacts of pass (fp, j, lp) on the pass's signal and measurement (pass_s_, pass_m_),
  /// added to the line's sums and to its noise components.
  void add_artefact_pass(int j, int fp, int lp);
  /// Mains pickup at the scan time of every pixel of the pass into hum_.
  void hum_of_pass(int j, int fp, int lp);
  void deliver_row(void* row);

  const RenderJob& job_;
  const ScanTimeline& timeline_;
  const FrameArtefacts& art_;
  const FastNormal& fast_normal_;
  const SmallPoisson& small_poisson_;
  int W_, n_fp_, n_lp_, bits_;
  float inv_pass_, fn_ref_, inv_ref_, fgain_, foff_, fdet_, ffull_;
  bool shot_;
  bool art_on_ = false;  ///< any artefact but jitter (which the raster applies): own path
  float lp_alpha_ = 1;   ///< first-order low-pass step 1 - exp(-t_pixel / tau); 1 = none
  std::vector<float> line_s_, line_m_;        ///< the line's sums of signal and measurement
  std::vector<float> pass_s_, pass_m_, hum_;  ///< one pass, before the artefacts
  /// The line's sums of the noise sources: white (shot + detector, after the line gain), line
  /// gain, line offset, hum; each W long, low-passed as the signal.
  std::vector<float> line_c_;
  cv::Mat acc_sig_, acc_meas_, acc_c_;  ///< sums over the frame passes (frame_repeat > 1)
  std::vector<float> row_share_;        ///< share of its sources' noise a pixel delivers
  double sum_c_ = 0, sum_c2_ = 0, sum_n_ = 0, sum_n2_ = 0;
  double sum_rm_ = 0, sum_rm2_ = 0, sum_e0_ = 0, sum_e1_ = 0;  ///< row means, within-row lag 0/1
  double src_s_[4] = {0, 0, 0, 0}, src_s2_[4] = {0, 0, 0, 0};  ///< sources, grey levels
  std::size_t n_ = 0, rows_ = 0;
};

}  // namespace semservo::sim
