#include "detector.hpp"

#include <algorithm>
#include <cmath>

namespace semservo::sim {
namespace {
constexpr double kElectronC = 1.602176634e-19;
}  // namespace

Detector::Detector(const RenderJob& job, int frame_passes, int line_passes)
    : job_(job),
      fast_normal_(FastNormal::instance()),
      small_poisson_(SmallPoisson::instance()),
      W_(job.s.out_w()),
      n_fp_(frame_passes),
      n_lp_(line_passes),
      bits_(static_cast<int>(job.s.bit_depth)),
      line_s_(static_cast<std::size_t>(W_)),
      line_m_(static_cast<std::size_t>(W_)) {
  const SemSettings& s = job.s;
  // Electrons and detector noise of one pass; the passes are averaged.
  const double n_ref = job.eff * s.probe_current_pa * 1e-12 * s.dwell_ns * 1e-9 / kElectronC;
  const double det_sigma = job.det_noise * std::sqrt(1000.0 / s.dwell_ns);
  const double gain = 0.8 * std::pow(10.0, (job.contrast - 50) / 50.0);
  const double offset = 0.5 + (job.brightness - 50) / 100.0;
  const double full = bits_ == 16 ? 65535.0 : 255.0;
  if (n_fp_ > 1) {
    acc_sig_ = cv::Mat::zeros(s.out_h(), W_, CV_32F);
    acc_meas_ = cv::Mat::zeros(s.out_h(), W_, CV_32F);
  }
  inv_pass_ = 1.0f / static_cast<float>(n_fp_ * n_lp_);
  fn_ref_ = static_cast<float>(n_ref);
  inv_ref_ = n_ref > 0 ? 1.0f / fn_ref_ : 0.0f;
  fgain_ = static_cast<float>(gain), foff_ = static_cast<float>(offset - 0.5 * gain);
  fdet_ = static_cast<float>(det_sigma), ffull_ = static_cast<float>(full);
  shot_ = job.shot_noise && n_ref > 0;
}

void Detector::measure_pass(const float* clean, int j, int fp, int lp) {
  const auto pass_id = static_cast<std::uint64_t>(fp * n_lp_ + lp);
  Rng rng(pass_id == 0 ? mix64(job_.noise_seed, static_cast<std::uint64_t>(j))
                       : mix64(job_.noise_seed, static_cast<std::uint64_t>(j), pass_id));
  double line_gain = job_.gain_current;
  if (job_.insulating && job_.charge > 0) line_gain *= 1.0 + 0.05 * job_.charge * rng.normal();
  const auto lgain = static_cast<float>(line_gain);
  // Locals, not members, in the pixel loop: the stores through float* could alias a member.
  const int W = W_;
  const bool shot = shot_;
  const float fn_ref = fn_ref_, inv_ref = inv_ref_, fdet = fdet_;
  const FastNormal& fast_normal = fast_normal_;
  const SmallPoisson& small_poisson = small_poisson_;
  float* line_s = line_s_.data();
  float* line_m = line_m_.data();
  for (int i = 0; i < W; ++i) {
    const float sig = std::max(0.0f, clean[i] * lgain);
    float meas = sig;
    const std::uint64_t rbits = rng.next();
    if (shot) {
      const float lam = sig * fn_ref;
      // Normal approximation above 12 electrons (skewness < 0.29), exact inversion below.
      const float cnt =
          lam >= 12.0f ? std::max(0.0f, lam + std::sqrt(lam) *
                                                  fast_normal(static_cast<std::uint32_t>(rbits)))
                       : static_cast<float>(small_poisson(lam, rng.next()));
      meas = cnt * inv_ref;
    }
    meas += fdet * fast_normal(static_cast<std::uint32_t>(rbits >> 32));
    if (lp == 0) {
      line_s[i] = sig, line_m[i] = meas;
    } else {
      line_s[i] += sig, line_m[i] += meas;
    }
  }
}

void Detector::end_line(int j, int fp, cv::Mat& image) {
  if (n_fp_ > 1) {
    float* as = acc_sig_.ptr<float>(j);
    float* am = acc_meas_.ptr<float>(j);
    for (int i = 0; i < W_; ++i) as[i] += line_s_[i], am[i] += line_m_[i];
    if (fp < n_fp_ - 1) return;
    std::copy(as, as + W_, line_s_.begin());
    std::copy(am, am + W_, line_m_.begin());
  }
  deliver_row(image.ptr(j));
}

// The average of the passes: detector output, clipping and quantisation. The truth's SNR is
// taken after clipping: taken before, it overstated the image SNR by about 1 dB at the default
// brightness/contrast, where 4-22 % of a gold-on-carbon frame saturates and the clipped pixels
// carry no noise.
void Detector::deliver_row(void* rowp) {
  // Locals, not members, in the pixel loop: a store through uint8_t* may alias any member.
  const int W = W_, bits = bits_;
  const float inv_pass = inv_pass_, foff = foff_, fgain = fgain_, ffull = ffull_;
  const float* line_s = line_s_.data();
  const float* line_m = line_m_.data();
  double sc = 0, sc2 = 0, sn = 0, sn2 = 0;
  for (int i = 0; i < W; ++i) {
    const float sig = line_s[i] * inv_pass, meas = line_m[i] * inv_pass;
    const float vc = foff + fgain * sig;
    const float dn = fgain * (meas - sig);
    const auto q = static_cast<int>(std::min(std::max(vc + dn, 0.0f), 1.0f) * ffull + 0.5f);
    const auto qc = static_cast<int>(std::min(std::max(vc, 0.0f), 1.0f) * ffull + 0.5f);
    const double d = q - qc;
    sc += qc, sc2 += double(qc) * qc, sn += d, sn2 += d * d;
    if (bits == 16)
      static_cast<std::uint16_t*>(rowp)[i] = static_cast<std::uint16_t>(q);
    else
      static_cast<std::uint8_t*>(rowp)[i] = static_cast<std::uint8_t>(q);
  }
  sum_c_ += sc, sum_c2_ += sc2, sum_n_ += sn, sum_n2_ += sn2;
  n_ += static_cast<std::size_t>(W_);
}

double Detector::snr_db() const {
  if (n_ == 0) return 0;
  const double mean = sum_c_ / n_;
  const double var_c = std::max(sum_c2_ / n_ - mean * mean, 0.0);
  const double mean_n = sum_n_ / n_;
  const double var_n = std::max(sum_n2_ / n_ - mean_n * mean_n, 0.0);
  return var_n > 0 ? 10 * std::log10(std::max(var_c, 1e-30) / var_n) : 300.0;
}

}  // namespace semservo::sim
