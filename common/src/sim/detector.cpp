#include "detector.hpp"

#include <algorithm>
#include <cmath>

namespace semservo::sim {
namespace {
constexpr double kElectronC = 1.602176634e-19;
}  // namespace

Detector::Detector(const RenderJob& job, const ScanTimeline& timeline,
                   const FrameArtefacts& artefacts)
    : job_(job),
      timeline_(timeline),
      art_(artefacts),
      fast_normal_(FastNormal::instance()),
      small_poisson_(SmallPoisson::instance()),
      W_(job.s.out_w()),
      n_fp_(timeline.frame_passes()),
      n_lp_(timeline.line_passes()),
      bits_(static_cast<int>(job.s.bit_depth)),
      line_s_(static_cast<std::size_t>(W_)),
      line_m_(static_cast<std::size_t>(W_)),
      row_share_(static_cast<std::size_t>(W_)) {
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
  const ScanArtefacts& a = artefacts.config();
  art_on_ = a.line_offset_sd > 0 || a.line_gain_sd > 0 || a.hum_amplitude > 0 || a.bandwidth_hz > 0;
  if (!art_on_) return;
  // First-order low-pass, tau = 1 / (2 pi bandwidth), stepped by the pixel time.
  if (a.bandwidth_hz > 0)
    lp_alpha_ =
        static_cast<float>(1.0 - std::exp(-timeline.pixel_ns() * 1e-9 * 2 * M_PI * a.bandwidth_hz));
  const auto w = static_cast<std::size_t>(W_);
  pass_s_.resize(w), pass_m_.resize(w), hum_.assign(w, 0.0f), line_c_.resize(4 * w);
  if (n_fp_ > 1) acc_c_ = cv::Mat::zeros(s.out_h(), 4 * W_, CV_32F);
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
  // With artefacts the pass goes to its own buffers first (add_artefact_pass sums it).
  const bool first = art_on_ || lp == 0;
  float* line_s = art_on_ ? pass_s_.data() : line_s_.data();
  float* line_m = art_on_ ? pass_m_.data() : line_m_.data();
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
    if (first) {
      line_s[i] = sig, line_m[i] = meas;
    } else {
      line_s[i] += sig, line_m[i] += meas;
    }
  }
  if (art_on_) add_artefact_pass(j, fp, lp);
}

void Detector::hum_of_pass(int j, int fp, int lp) {
  const ScanArtefacts& a = art_.config();
  if (a.hum_amplitude <= 0) return;
  // Pixel i is scanned at pass_time + i (t_D + t_d) (eq. 2.2). Line-locked: the line trigger
  // waits for the same mains phase, so every line starts at hum_phase_rad. Otherwise the mains
  // runs on with the world clock (phase hum_phase_rad at t = 0).
  double cycles0 = 0;
  if (!a.hum_line_locked) {
    const double t_s = static_cast<double>(timeline_.pass_time(fp, j, lp)) * 1e-9;
    cycles0 = std::fmod(a.hum_hz * t_s, 1.0);
  }
  const double phi0 = 2 * M_PI * cycles0 + a.hum_phase_rad;
  const double dphi = 2 * M_PI * a.hum_hz * timeline_.pixel_ns() * 1e-9;
  // sin(phi0 + i dphi) by rotating a phasor: one sine and cosine per line, not per pixel.
  const double cr = std::cos(dphi), sr = std::sin(dphi);
  double c = std::cos(phi0), sn = std::sin(phi0);
  for (int i = 0; i < W_; ++i) {
    hum_[static_cast<std::size_t>(i)] = static_cast<float>(a.hum_amplitude * sn);
    const double c1 = c * cr - sn * sr;
    sn = sn * cr + c * sr, c = c1;
  }
}

// The amplifier chain after the detector: out = g (signal + noise) + offset + hum, low-passed
// causally along the scan. Every part goes through the same linear filter, so the clean twin is
// the low-passed signal and each noise source stays separate. At the line start the filter has
// settled during the line dead time on everything but the white noise (its state starts at 0).
void Detector::add_artefact_pass(int j, int fp, int lp) {
  const LineDraw& d = art_.at(fp, j, lp);
  hum_of_pass(j, fp, lp);
  const auto g = static_cast<float>(d.gain), off = static_cast<float>(d.offset);
  const float alpha = lp_alpha_;
  const int W = W_;
  const bool first = lp == 0;
  const float* ps = pass_s_.data();
  const float* pm = pass_m_.data();
  const float* hum = hum_.data();
  float* line_s = line_s_.data();
  float* line_m = line_m_.data();
  float* cw = line_c_.data();
  float* cg = cw + W;
  float* co = cg + W;
  float* ch = co + W;
  float ys = ps[0], yw = 0, yg = (g - 1) * ps[0], yo = off, yh = hum[0];
  for (int i = 0; i < W; ++i) {
    ys += alpha * (ps[i] - ys);
    yw += alpha * (g * (pm[i] - ps[i]) - yw);
    yg += alpha * ((g - 1) * ps[i] - yg);
    yo += alpha * (off - yo);
    yh += alpha * (hum[i] - yh);
    const float meas = ys + yw + yg + yo + yh;
    if (first) {
      line_s[i] = ys, line_m[i] = meas, cw[i] = yw, cg[i] = yg, co[i] = yo, ch[i] = yh;
    } else {
      line_s[i] += ys, line_m[i] += meas, cw[i] += yw, cg[i] += yg, co[i] += yo, ch[i] += yh;
    }
  }
}

void Detector::end_line(int j, int fp, cv::Mat& image) {
  if (n_fp_ > 1) {
    float* as = acc_sig_.ptr<float>(j);
    float* am = acc_meas_.ptr<float>(j);
    for (int i = 0; i < W_; ++i) as[i] += line_s_[i], am[i] += line_m_[i];
    if (art_on_) {
      float* ac = acc_c_.ptr<float>(j);
      for (int i = 0; i < 4 * W_; ++i) ac[i] += line_c_[static_cast<std::size_t>(i)];
      if (fp == n_fp_ - 1) std::copy(ac, ac + 4 * W_, line_c_.begin());
    }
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
  float* share = row_share_.data();
  double sc = 0, sc2 = 0, sn = 0, sn2 = 0, s11 = 0, sw = 0, sw2 = 0, d_prev = 0, d_first = 0;
  for (int i = 0; i < W; ++i) {
    const float sig = line_s[i] * inv_pass, meas = line_m[i] * inv_pass;
    const float vc = foff + fgain * sig;
    const float dn = fgain * (meas - sig);
    const auto q = static_cast<int>(std::min(std::max(vc + dn, 0.0f), 1.0f) * ffull + 0.5f);
    const auto qc = static_cast<int>(std::min(std::max(vc, 0.0f), 1.0f) * ffull + 0.5f);
    const double d = q - qc;
    sc += qc, sc2 += double(qc) * qc, sn += d, sn2 += d * d;
    // The noise by source: where the pixel clips, what is left of its noise (d) over what the
    // sources brought (dn) is the share each source keeps, so the sources add up to d.
    const float v = vc + dn;
    const bool clipped = !(vc > 0 && vc < 1 && v > 0 && v < 1);
    const double raw = static_cast<double>(dn) * ffull;
    share[i] = !clipped ? 1.0f : raw != 0 ? static_cast<float>(d / raw) : 0.0f;
    const double white = clipped ? d : raw;  // all of it, without artefacts
    sw += white, sw2 += white * white, s11 += d * d_prev, d_prev = d;
    if (i == 0) d_first = d;
    if (bits == 16)
      static_cast<std::uint16_t*>(rowp)[i] = static_cast<std::uint16_t>(q);
    else
      static_cast<std::uint8_t*>(rowp)[i] = static_cast<std::uint8_t>(q);
  }
  sum_c_ += sc, sum_c2_ += sc2, sum_n_ += sn, sum_n2_ += sn2;
  n_ += static_cast<std::size_t>(W_);
  // Row mean m, and the within-row lag-0 and lag-1 sums about it (the along-scan correlation
  // of the noise, line stripes apart): sum (d_i - m)^2 and sum (d_i - m)(d_i+1 - m).
  const double m = sn / W;
  sum_rm_ += m, sum_rm2_ += m * m, ++rows_;
  sum_e0_ += sn2 - W * m * m;
  sum_e1_ += s11 - m * (2 * sn - d_first - d_prev) + (W - 1) * m * m;
  if (!art_on_) {
    src_s_[0] += sw, src_s2_[0] += sw2;
    return;
  }
  // With artefacts: each source (signal units) at its pixel's share, in grey levels.
  const double to_grey = static_cast<double>(inv_pass) * fgain * ffull;
  for (int k = 0; k < 4; ++k) {
    const float* c = line_c_.data() + static_cast<std::size_t>(k) * W;
    double s1 = 0, s2 = 0;
    for (int i = 0; i < W; ++i) {
      const double x = share[i] * to_grey * c[i];
      s1 += x, s2 += x * x;
    }
    src_s_[k] += s1, src_s2_[k] += s2;
  }
}

double Detector::snr_db() const {
  if (n_ == 0) return 0;
  const double mean = sum_c_ / n_;
  const double var_c = std::max(sum_c2_ / n_ - mean * mean, 0.0);
  const double mean_n = sum_n_ / n_;
  const double var_n = std::max(sum_n2_ / n_ - mean_n * mean_n, 0.0);
  return var_n > 0 ? 10 * std::log10(std::max(var_c, 1e-30) / var_n) : 300.0;
}

Truth::Noise Detector::noise() const {
  Truth::Noise t;
  if (n_ == 0) return t;
  const auto n = static_cast<double>(n_);
  auto sd = [n](double s1, double s2) {
    return std::sqrt(std::max(s2 / n - (s1 / n) * (s1 / n), 0.0));
  };
  t.white_std = sd(src_s_[0], src_s2_[0]);
  t.line_gain_std = sd(src_s_[1], src_s2_[1]);
  t.line_offset_std = sd(src_s_[2], src_s2_[2]);
  t.hum_std = sd(src_s_[3], src_s2_[3]);
  t.total_std = sd(sum_n_, sum_n2_);
  const auto rows = static_cast<double>(rows_);
  const double var_rm = std::max(sum_rm2_ / rows - (sum_rm_ / rows) * (sum_rm_ / rows), 0.0);
  if (t.total_std > 0) t.line_noise_fraction = var_rm / (t.total_std * t.total_std);
  // Lag-1 over lag-0 of the within-row deviations, each per pair / per pixel.
  if (sum_e0_ > 0 && W_ > 1) t.scan_correlation = (sum_e1_ / (rows * (W_ - 1))) / (sum_e0_ / n);
  t.jitter_px_rms = art_.jitter_rms_px();
  return t;
}

}  // namespace semservo::sim
