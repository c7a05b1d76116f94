#pragma once
// Drift registration under scan-line jitter (issue O, item 3): the statistical share of the
// jitter in a phase-correlation translation estimate, predicted from the frames, and pairs of
// simulator frames with known drift registered with and without jitter.
// Shared by tests/unit/registration/test_registration_jitter.cpp and drift_experiments.cpp.
//
// Theory (docs/results/drift.md, "Under scan-line jitter"). Line y of a frame is scanned
// j(y) px off along x, j independent per line with RMS sigma_j, so between two frames line y
// moves by delta(y) = j2(y) - j1(y), of variance 2 sigma_j^2. To first order the current frame
// gains -delta(y) w dS/dx (w the correlator's taper, S the clean image). The phase-correlation
// peak of C = G F* / |G F*|^alpha over the refinement band sits where
//   M (d - d0) = sum_k k Wf(k) Im(dG(k) F*(k)),  M = sum_k k k^T Wf(k) |F(k)|^2,
// Wf = |G F*|^-alpha the whitening on the band (0 outside). By Parseval the right side is
//   sum_y delta(y) (a_y, c_y),  a_y = sum_x p(x, y) qx(x, y),  c_y = sum_x p(x, y) qy(x, y),
// p = w dS/dx, and (qx, qy) the gradient of the clean image filtered by Wf on the band. So the
// jitter's error is a weighted mean of the lines' shifts, each line weighted by its x-gradient
// energy as the correlator sees it: cov = 2 sigma_j^2 M^-1 (sum_y [a c]^T [a c]) M^-T, and in x
//   sigma_x = sigma_j sqrt(2 / H_eff),  H_eff = (sum_y a_y)^2 / sum_y a_y^2 <= H,
// while y sees only the lines' x/y gradient cross terms c_y (zero on average: second order).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <stdexcept>
#include <vector>

#include <opencv2/core.hpp>

#include "drift_rig.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::experiments {

/// The jitter's predicted share of the translation error (px RMS per axis) and H_eff.
struct JitterShare {
  double x_px = 0, y_px = 0;
  double lines_eff = 0;  ///< H_eff: lines that carry the x estimate
};

namespace jitter_detail {

/// Zero mean, unit std, times the correlator's Tukey taper (PhaseCorrelationOptions).
inline cv::Mat tapered(const cv::Mat& image, double fraction, cv::Mat* taper_dx = nullptr) {
  cv::Mat z;
  image.convertTo(z, CV_64F);
  cv::Scalar m, sd;
  cv::meanStdDev(z, m, sd);
  z = (z - m[0]) / std::max(sd[0], 1e-12);
  // Taper along one axis and its derivative: 0.5 - 0.5 cos(pi d / edge) within edge of a side.
  auto axis = [fraction](int n, std::vector<double>& v, std::vector<double>& dv) {
    v.assign(static_cast<size_t>(n), 1.0);
    dv.assign(static_cast<size_t>(n), 0.0);
    const double edge = fraction * n;
    if (edge < 1) return;
    for (int i = 0; i < n; ++i) {
      const bool left = i + 0.5 < n - i - 0.5;
      const double d = left ? i + 0.5 : n - i - 0.5;
      if (d >= edge) continue;
      v[static_cast<size_t>(i)] = 0.5 - 0.5 * std::cos(M_PI * d / edge);
      dv[static_cast<size_t>(i)] = (left ? 0.5 : -0.5) * M_PI / edge * std::sin(M_PI * d / edge);
    }
  };
  std::vector<double> wy, dwy, wx, dwx;
  axis(z.rows, wy, dwy);
  axis(z.cols, wx, dwx);
  if (taper_dx) taper_dx->create(z.size(), CV_64F);
  for (int y = 0; y < z.rows; ++y) {
    double* row = z.ptr<double>(y);
    double* drow = taper_dx ? taper_dx->ptr<double>(y) : nullptr;
    for (int x = 0; x < z.cols; ++x) {
      if (drow) drow[x] = row[x] * wy[static_cast<size_t>(y)] * dwx[static_cast<size_t>(x)];
      row[x] *= wy[static_cast<size_t>(y)] * wx[static_cast<size_t>(x)];
    }
  }
  return z;
}

inline int signed_freq(int i, int n) { return i <= n / 2 ? i : i - n; }

/// Real part of the inverse DFT of spectrum * (i k) along x (axis 0) or y (axis 1), times
/// `weight` (same size, real; empty = 1); frequencies outside the band (ub, vb; < 0 = all but
/// the Nyquist ones) are dropped.
inline cv::Mat derivative(const cv::Mat& spectrum, int axis, const cv::Mat& weight, int ub,
                          int vb) {
  const int h = spectrum.rows, w = spectrum.cols;
  cv::Mat s(spectrum.size(), CV_64FC2);
  for (int y = 0; y < h; ++y) {
    const int u = signed_freq(y, h);
    for (int x = 0; x < w; ++x) {
      const int v = signed_freq(x, w);
      const bool in = ub < 0 ? (2 * std::abs(u) < h && 2 * std::abs(v) < w)
                             : (std::abs(u) <= ub && std::abs(v) <= vb);
      const double k = axis == 0 ? 2 * M_PI * v / w : 2 * M_PI * u / h;
      const cv::Vec2d f = spectrum.at<cv::Vec2d>(y, x);
      const double g = in ? k * (weight.empty() ? 1.0 : weight.at<double>(y, x)) : 0.0;
      s.at<cv::Vec2d>(y, x) = cv::Vec2d(-f[1] * g, f[0] * g);  // i k f
    }
  }
  cv::Mat out;
  cv::dft(s, out, cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
  return out;
}

}  // namespace jitter_detail

/// The jitter's predicted share of phase correlation's translation error for a pair whose
/// frames are `reference` and `current` (as observed, noise included: they set the whitening)
/// and whose clean content is `clean` (a noise-free frame of the reference's field), each line
/// of both frames off by sigma_j_px RMS along x. Throws std::invalid_argument on empty or
/// mismatched images or a negative sigma.
inline JitterShare predicted_jitter_share(const cv::Mat& clean, const cv::Mat& reference,
                                          const cv::Mat& current, double sigma_j_px,
                                          const vision::PhaseCorrelationOptions& o = {}) {
  if (clean.empty() || clean.size() != reference.size() || clean.size() != current.size())
    throw std::invalid_argument(
        "predicted_jitter_share: clean, reference, current must be "
        "non-empty and of one size");
  if (!(sigma_j_px >= 0))
    throw std::invalid_argument("predicted_jitter_share: sigma_j_px must be >= 0");
  using namespace jitter_detail;
  const int h = clean.rows, w = clean.cols;
  const int cap = std::max(4, o.max_band_frequencies);
  const int ub = std::clamp(static_cast<int>(std::floor(o.band_fraction * h / 2.0)), 1, cap);
  const int vb = std::clamp(static_cast<int>(std::floor(o.band_fraction * w / 2.0)), 1, cap);
  cv::Mat taper_dx, S, F1, F2;
  cv::dft(tapered(clean, o.taper_fraction, &taper_dx), S, cv::DFT_COMPLEX_OUTPUT);
  cv::dft(tapered(reference, o.taper_fraction), F1, cv::DFT_COMPLEX_OUTPUT);
  cv::dft(tapered(current, o.taper_fraction), F2, cv::DFT_COMPLEX_OUTPUT);
  // Wf = |G F*|^-alpha, as the correlator whitens; M = sum k k^T Wf |S|^2 on the band.
  cv::Mat wf(S.size(), CV_64F);
  cv::Matx22d M = cv::Matx22d::zeros();
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const cv::Vec2d a = F1.at<cv::Vec2d>(y, x), b = F2.at<cv::Vec2d>(y, x);
      const double mag = std::hypot(a[0], a[1]) * std::hypot(b[0], b[1]);
      const double wgt = 1.0 / (std::pow(mag, o.whitening_alpha) + 1e-300);
      wf.at<double>(y, x) = wgt;
      const int u = signed_freq(y, h), v = signed_freq(x, w);
      if (std::abs(u) > ub || std::abs(v) > vb) continue;
      const cv::Vec2d s = S.at<cv::Vec2d>(y, x);
      const double e = wgt * (s[0] * s[0] + s[1] * s[1]);
      const cv::Vec2d k(2 * M_PI * v / w, 2 * M_PI * u / h);
      M += cv::Matx22d(k[0] * k[0], k[0] * k[1], k[0] * k[1], k[1] * k[1]) * e;
    }
  M *= 1.0 / (static_cast<double>(h) * w);  // Parseval, to the spatial sums below
  // p = w dS/dx = d(w S)/dx - S dw/dx; q = grad of the clean image whitened on the band.
  const cv::Mat p = derivative(S, 0, {}, -1, -1) - taper_dx;
  const cv::Mat qx = derivative(S, 0, wf, ub, vb), qy = derivative(S, 1, wf, ub, vb);
  double saa = 0, sac = 0, scc = 0, sa = 0;
  for (int y = 0; y < h; ++y) {
    const double a = p.row(y).dot(qx.row(y)), c = p.row(y).dot(qy.row(y));
    saa += a * a;
    sac += a * c;
    scc += c * c;
    sa += a;
  }
  const cv::Matx22d Mi = M.inv();
  const cv::Matx22d cov =
      Mi * cv::Matx22d(saa, sac, sac, scc) * Mi.t() * (2 * sigma_j_px * sigma_j_px);
  JitterShare out;
  out.x_px = std::sqrt(std::max(0.0, cov(0, 0)));
  out.y_px = std::sqrt(std::max(0.0, cov(1, 1)));
  out.lines_eff = saa > 0 ? sa * sa / saa : 0;
  return out;
}

/// `image` (single channel) with line y moved by shift_px[y] along x (content at x lands at
/// x + shift), by a Fourier phase ramp along the line (periodic), as float. For checking the
/// prediction on known row shifts, independently of how the simulator draws its jitter.
inline cv::Mat shift_lines(const cv::Mat& image, const std::vector<double>& shift_px) {
  if (image.empty() || static_cast<int>(shift_px.size()) != image.rows)
    throw std::invalid_argument("shift_lines: one shift per line of a non-empty image");
  cv::Mat f, out(image.size(), CV_32F);
  image.convertTo(f, CV_64F);
  const int w = f.cols;
  for (int y = 0; y < f.rows; ++y) {
    cv::Mat spec, line;
    cv::dft(f.row(y), spec, cv::DFT_COMPLEX_OUTPUT);
    for (int x = 0; x < w; ++x) {
      const int v = jitter_detail::signed_freq(x, w);
      // The Nyquist term of an even line has no sign: keep it real (its cosine part).
      const double ph = -2 * M_PI * v * shift_px[static_cast<size_t>(y)] / w;
      cv::Vec2d& c = spec.at<cv::Vec2d>(0, x);
      const cv::Vec2d z(c[0] * std::cos(ph) - c[1] * std::sin(ph),
                        c[0] * std::sin(ph) + c[1] * std::cos(ph));
      c = 2 * v == w ? cv::Vec2d(z[0], 0) : z;
    }
    cv::dft(spec, line, cv::DFT_INVERSE | cv::DFT_SCALE | cv::DFT_REAL_OUTPUT);
    line.convertTo(out.row(y), CV_32F);
  }
  return out;
}

/// A clean frame of the drift field (DriftRig at 10,000x, size x size) and two independent
/// realisations of the simulator's noise there (a noisy frame minus its noise-free twin, same
/// seed and drift; the second 30 s later), as float.
struct NoiseFields {
  cv::Mat clean, noise_a, noise_b;
};

inline NoiseFields sim_noise_fields(int size, std::uint64_t seed) {
  auto make = [size, seed](bool noise) {
    DriftRig rig(10000, seed, [noise](sim::WorldConfig& c) {
      if (!noise) {
        c.shot_noise = false;
        c.detector_noise = 0;
      }
    });
    rig.set("width", size);
    rig.set("height", size);
    return rig;
  };
  DriftRig noisy = make(true), clean = make(false);
  auto as_float = [](const cv::Mat& m) {
    cv::Mat f;
    m.convertTo(f, CV_32F);
    return f;
  };
  NoiseFields f;
  f.clean = as_float(clean.acquire().first);
  f.noise_a = as_float(noisy.acquire().first) - f.clean;
  noisy.world->advance_time_s(30);
  clean.world->advance_time_s(30);
  f.noise_b = as_float(noisy.acquire().first) - as_float(clean.acquire().first);
  return f;
}

/// Phase correlation's error from known line shifts: both frames are the clean field with each
/// line moved by a Gaussian draw of sd sigma_px (reference plus noise_a, current plus noise_b,
/// no drift), `trials` draws; measured = RMS over the draws of the estimate with the shifts
/// minus the estimate without (same noise), beside the prediction.
struct LineShiftCheck {
  double measured_x_px = 0, measured_y_px = 0;
  JitterShare predicted;
  bool ok = true;  ///< every registration succeeded
};

inline LineShiftCheck line_shift_check(const NoiseFields& fr, double sigma_px, int trials,
                                       unsigned seed) {
  const cv::Mat ref0 = fr.clean + fr.noise_a, cur0 = fr.clean + fr.noise_b;
  vision::PhaseCorrelator pc;
  LineShiftCheck out;
  out.predicted = predicted_jitter_share(fr.clean, ref0, cur0, sigma_px, pc.options());
  const vision::Registration white = pc.estimate(ref0, cur0);
  out.ok = white.ok;
  std::mt19937 rng(seed);
  std::normal_distribution<double> z(0, sigma_px);
  std::vector<double> j1(static_cast<size_t>(fr.clean.rows)), j2 = j1;
  double sx = 0, sy = 0;
  for (int t = 0; t < trials; ++t) {
    for (auto* j : {&j1, &j2})
      for (double& v : *j) v = z(rng);
    const vision::Registration r =
        pc.estimate(shift_lines(fr.clean, j1) + fr.noise_a, shift_lines(fr.clean, j2) + fr.noise_b);
    out.ok = out.ok && r.ok;
    sx += std::pow(r.dx_px - white.dx_px, 2);
    sy += std::pow(r.dy_px - white.dy_px, 2);
  }
  out.measured_x_px = std::sqrt(sx / std::max(1, trials));
  out.measured_y_px = std::sqrt(sy / std::max(1, trials));
  return out;
}

/// Where the pairs are taken: DriftRig's field (gold on carbon, `thesis` drift) at a size and
/// dwell; pairs are two frames 30 s apart, each pair 60 s after the last.
struct JitterPairSetup {
  double magnification = 10000;
  int size_px = 512;
  double dwell_ns = 360;
  std::uint64_t seed = 3;
};

/// One pair's translation error (estimate - truth, px) without and with jitter, at the operating
/// point and noise-free. The worlds share seed and drift, so the noise-free pair with and
/// without jitter differ by the jitter alone; the noisy ones do not pair up that well (the
/// simulator's shot-noise sampling draws anew where the signal moves), so the jitter's share
/// there is read from RMS over pairs.
struct JitterPairErrors {
  cv::Point2d phase_white, phase_jitter;      ///< PhaseCorrelator, noisy frames
  cv::Point2d default_white, default_jitter;  ///< Registrar with default options, noisy frames
  cv::Point2d clean_white, clean_jitter;      ///< PhaseCorrelator, noise-free frames
  bool ok = true;                             ///< every registration succeeded
  JitterShare predicted;                      ///< noisy frames, at the realised jitter
  JitterShare predicted_clean;                ///< noise-free frames, at the realised jitter
  double jitter_rms_px = 0;                   ///< realised over both jittered frames
  double snr_db = 0;                          ///< true SNR of the noisy reference
};

/// The jitter RMS of the rig's last frame from truth; the configured RMS where truth does not
/// report it (0 with jitter configured).
inline double realised_jitter(const DriftRig& rig, double configured) {
  const double t = rig.world->truth().noise.jitter_px_rms;
  return t > 0 ? t : configured;
}

/// `pairs` pairs at jitter_px_rms, each scanned by four worlds of one seed: noisy and noise-free,
/// each without and with jitter. The noise-free frame without jitter is the clean content the
/// prediction needs.
inline std::vector<JitterPairErrors> jitter_pairs(const JitterPairSetup& s, double jitter_px_rms,
                                                  int pairs) {
  auto make = [&s](double jitter, bool noise) {
    DriftRig rig(s.magnification, s.seed, [&](sim::WorldConfig& c) {
      c.artefacts.jitter_px_rms = jitter;
      if (!noise) {
        c.shot_noise = false;
        c.detector_noise = 0;
      }
    });
    rig.set("width", s.size_px);
    rig.set("height", s.size_px);
    rig.set("dwell_ns", s.dwell_ns);
    return rig;
  };
  // 0: noisy, 1: noisy + jitter, 2: clean, 3: clean + jitter
  std::vector<DriftRig> rigs = {make(0, true), make(jitter_px_rms, true), make(0, false),
                                make(jitter_px_rms, false)};
  vision::PhaseCorrelator pc;
  vision::Registrar reg;
  std::vector<JitterPairErrors> out;
  for (int i = 0; i < pairs; ++i) {
    JitterPairErrors e;
    std::vector<cv::Mat> f0, f1;
    cv::Point2d t0, t1;
    double jit2 = 0;
    for (int half = 0; half < 2; ++half) {
      for (std::size_t w = 0; w < rigs.size(); ++w) {
        auto [img, t] = rigs[w].acquire();
        (half == 0 ? f0 : f1).push_back(img);
        if (w == 0) (half == 0 ? t0 : t1) = t;
        if (w == 0 && half == 0) e.snr_db = rigs[w].world->truth().snr_db;
        if (w == 1) jit2 += std::pow(realised_jitter(rigs[w], jitter_px_rms), 2);
        rigs[w].world->advance_time_s(30.0);
      }
    }
    const cv::Point2d truth = t1 - t0;  // the same in every world (one seed, one drift)
    auto err = [&](const vision::Registration& r) {
      e.ok = e.ok && r.ok;
      return cv::Point2d(r.dx_px, r.dy_px) - truth;
    };
    e.phase_white = err(pc.estimate(f0[0], f1[0]));
    e.phase_jitter = err(pc.estimate(f0[1], f1[1]));
    e.clean_white = err(pc.estimate(f0[2], f1[2]));
    e.clean_jitter = err(pc.estimate(f0[3], f1[3]));
    reg.set_reference(f0[0]);
    e.default_white = err(reg.register_frame(f1[0]));
    reg.set_reference(f0[1]);
    e.default_jitter = err(reg.register_frame(f1[1]));
    e.jitter_rms_px = std::sqrt(0.5 * jit2);
    e.predicted = predicted_jitter_share(f0[2], f0[0], f1[0], e.jitter_rms_px, pc.options());
    e.predicted_clean = predicted_jitter_share(f0[2], f0[2], f1[2], e.jitter_rms_px, pc.options());
    out.push_back(e);
  }
  return out;
}

/// RMS over pairs of one error (axis 0 = x, 1 = y).
inline double rms_of(const std::vector<JitterPairErrors>& v, cv::Point2d JitterPairErrors::*m,
                     int axis) {
  double s = 0;
  for (const auto& e : v) s += std::pow(axis == 0 ? (e.*m).x : (e.*m).y, 2);
  return v.empty() ? 0 : std::sqrt(s / static_cast<double>(v.size()));
}

/// RMS over pairs of the difference of two errors of each pair (the jitter's own part when
/// they are the same pair with and without jitter on the same noise).
inline double rms_of_difference(const std::vector<JitterPairErrors>& v,
                                cv::Point2d JitterPairErrors::*with,
                                cv::Point2d JitterPairErrors::*without, int axis) {
  double s = 0;
  for (const auto& e : v) {
    const cv::Point2d d = e.*with - e.*without;
    s += std::pow(axis == 0 ? d.x : d.y, 2);
  }
  return v.empty() ? 0 : std::sqrt(s / static_cast<double>(v.size()));
}

/// RMS over pairs of a predicted share (axis 0 = x, 1 = y).
inline double rms_predicted(const std::vector<JitterPairErrors>& v,
                            JitterShare JitterPairErrors::*m, int axis) {
  double s = 0;
  for (const auto& e : v) s += std::pow(axis == 0 ? (e.*m).x_px : (e.*m).y_px, 2);
  return v.empty() ? 0 : std::sqrt(s / static_cast<double>(v.size()));
}

}  // namespace semservo::experiments
