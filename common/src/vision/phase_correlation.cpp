// Phase correlation with sub-pixel refinement (thesis eq. 5.28-5.33; Guizar-Sicairos, Thurman
// and Fienup, Opt. Lett. 33(2), 2008, "Efficient subpixel image registration algorithms").
#include <fftw3.h>

#include <chrono>
#include <cmath>
#include <complex>
#include <map>
#include <mutex>
#include <stdexcept>
#include <string>
#include <utility>

#include <Eigen/Dense>
#include <opencv2/core.hpp>

#include "registration_internal.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::vision {
namespace {

// FFTW's planner is not thread-safe; executing a plan on new arrays is. Plans live for the
// process, one pair per image size, created under this mutex.
struct PlanPair {
  fftwf_plan forward = nullptr;   // r2c, h x w -> h x (w/2+1)
  fftwf_plan backward = nullptr;  // c2r
};

PlanPair plans_for(int h, int w, bool measure) {
  // Never destroyed: task threads may still correlate while the process exits.
  static auto& cache = *new std::map<std::pair<int, int>, PlanPair>;
  std::lock_guard<std::mutex> lock(fftw_planner_mutex());
  auto it = cache.find({h, w});
  if (it != cache.end()) return it->second;
  const int wc = w / 2 + 1;
  float* in = fftwf_alloc_real(static_cast<size_t>(h) * w);
  fftwf_complex* out = fftwf_alloc_complex(static_cast<size_t>(h) * wc);
  // MEASURE pays off for the sizes used per frame; bound the planning time (per plan).
  fftwf_set_timelimit(0.5);
  const unsigned flags = measure ? FFTW_MEASURE : FFTW_ESTIMATE;
  PlanPair p;
  p.forward = fftwf_plan_dft_r2c_2d(h, w, in, out, flags);
  p.backward = fftwf_plan_dft_c2r_2d(h, w, out, in, flags);
  fftwf_free(in);
  fftwf_free(out);
  if (!p.forward || !p.backward) {
    throw std::runtime_error("phase correlation: FFTW could not plan a " + std::to_string(w) + "x" +
                             std::to_string(h) + " transform");
  }
  cache.emplace(std::make_pair(h, w), p);
  return p;
}

struct FftwDeleter {
  void operator()(void* p) const { fftwf_free(p); }
};
template <typename T>
using FftwPtr = std::unique_ptr<T, FftwDeleter>;

// Tukey (tapered cosine) window, separable; fraction 0.5 gives the Hann window.
cv::Mat taper_window(int h, int w, double fraction) {
  auto axis = [fraction](int n) {
    std::vector<float> v(static_cast<size_t>(n), 1.0f);
    const double edge = fraction * n;
    if (edge < 1) return v;
    for (int i = 0; i < n; ++i) {
      const double d = std::min(i + 0.5, n - i - 0.5);
      if (d < edge)
        v[static_cast<size_t>(i)] = static_cast<float>(0.5 - 0.5 * std::cos(M_PI * d / edge));
    }
    return v;
  };
  const auto wy = axis(h);
  const auto wx = axis(w);
  cv::Mat win(h, w, CV_32F);
  for (int y = 0; y < h; ++y) {
    float* row = win.ptr<float>(y);
    for (int x = 0; x < w; ++x) row[x] = wy[static_cast<size_t>(y)] * wx[static_cast<size_t>(x)];
  }
  return win;
}

/// Whitens the cross-power spectrum in place of G: C = G F* / |G F*|^alpha inside the band
/// |u| <= ub, v <= vb of the half spectrum (rows h, columns wc), zero outside (eq. 5.31).
/// Returns the sum of |C|^2 over the full spectrum (each Hermitian column of the half spectrum
/// counted twice), for the surface's statistics by Parseval. w: the surface's width.
double whiten_cross_spectrum(const std::complex<float>* F, std::complex<float>* G, int h, int w,
                             int wc, int ub, int vb, float alpha) {
  double energy = 0;
  // Plain float arithmetic: std::abs and the complex product go through hypotf and the
  // C99 Annex G checks, several times the cost of the whole loop.
  const int nv = std::min(vb + 1, wc);
  for (int y = 0; y < h; ++y) {
    const int u = y <= h / 2 ? y : y - h;
    float* g = reinterpret_cast<float*>(G + static_cast<size_t>(y) * wc);
    const float* f = reinterpret_cast<const float*>(F + static_cast<size_t>(y) * wc);
    if (std::abs(u) > ub) {
      std::fill(g, g + 2 * wc, 0.0f);
      continue;
    }
    for (int v = 0; v < nv; ++v) {
      const float gr = g[2 * v], gi = g[2 * v + 1], fr = f[2 * v], fi = f[2 * v + 1];
      const float cr = gr * fr + gi * fi;  // G conj(F)
      const float ci = gi * fr - gr * fi;
      const float norm = cr * cr + ci * ci;
      float wgt;
      if (alpha == 0.0f)
        wgt = 1.0f;
      else if (alpha == 0.5f)
        wgt = 1.0f / (std::sqrt(std::sqrt(norm)) + 1e-20f);
      else if (alpha == 1.0f)
        wgt = 1.0f / (std::sqrt(norm) + 1e-20f);
      else
        wgt = 1.0f / (std::pow(norm, 0.5f * alpha) + 1e-20f);
      g[2 * v] = cr * wgt;
      g[2 * v + 1] = ci * wgt;
    }
    double row = 0;
    for (int v = 0; v < nv; ++v) {
      const double e = static_cast<double>(g[2 * v]) * g[2 * v] +
                       static_cast<double>(g[2 * v + 1]) * g[2 * v + 1];
      row += (v == 0 || (w % 2 == 0 && v == w / 2)) ? e : 2 * e;
    }
    energy += row;
    std::fill(g + 2 * nv, g + 2 * wc, 0.0f);
  }
  return energy;
}

/// The band of the cross spectrum as a (2 ub + 1) x (vb + 1) matrix, rows u = -ub..ub, each
/// Hermitian column counted as often as it stands in the full spectrum.
Eigen::MatrixXcf keep_band(const std::complex<float>* G, int h, int w, int wc, int ub, int vb) {
  const int mu = 2 * ub + 1;
  const int nv = vb + 1;
  Eigen::MatrixXcf band(mu, nv);
  for (int i = 0; i < mu; ++i) {
    const int u = i - ub;
    const int y = u >= 0 ? u : u + h;
    const std::complex<float>* g = G + static_cast<size_t>(y) * wc;
    for (int v = 0; v < nv; ++v) {
      // Hermitian half spectrum: columns 1..w/2-1 stand for two conjugate terms.
      const float wv = (v == 0 || (w % 2 == 0 && v == w / 2)) ? 1.0f : 2.0f;
      band(i, v) = g[v] * wv;
    }
  }
  return band;
}

/// The correlation surface's integer peak and how far it stands out (peak - mean) / std.
struct SurfacePeak {
  cv::Point peak;
  double significance = 0;
};

/// mean: the cross spectrum's DC term; energy: the sum of |C|^2 over the full spectrum. FFTW's
/// unnormalised inverse gives sum_x s = N C_0 and sum_x s^2 = N sum_k |C_k|^2 (Parseval), so the
/// surface's mean and variance need no pass over it.
SurfacePeak surface_peak(const cv::Mat& surface, double mean, double energy) {
  SurfacePeak out;
  double maxv = 0;
  cv::minMaxLoc(surface, nullptr, &maxv, nullptr, &out.peak);
  const double var = std::max(0.0, energy - mean * mean);
  out.significance = var > 0 ? (maxv - mean) / std::sqrt(var) : 0.0;
  return out;
}

/// The correlation surface at any point, by the DFT of the kept band as a matrix product
/// (Guizar-Sicairos et al.).
struct BandDft {
  Eigen::MatrixXcf band;
  int h = 0, w = 0, ub = 0;

  /// Evaluates a (2 half + 1)^2 grid of spacing `step` centred on (y0, x0), with the band's
  /// half-widths us, vs (the coarse pass needs only low frequencies); its maximum in best_y,
  /// best_x, the grid in `values` when given.
  void evaluate(double y0, double x0, double step, int half, int us, int vs, double& best_y,
                double& best_x, Eigen::MatrixXf* values) const {
    const int k = 2 * half + 1;
    const int mus = 2 * us + 1, nvs = vs + 1;
    Eigen::MatrixXcf kernr(k, mus), kernc(nvs, k);
    // exp(i 2 pi f p / n) for consecutive frequencies f by a recurrence (one complex product
    // each, in double: the rounding after a few hundred steps is ~1e-14).
    auto phasor = [](double ph) { return std::complex<double>(std::cos(ph), std::sin(ph)); };
    for (int i = 0; i < k; ++i) {
      const double yi = y0 + (i - half) * step;
      const std::complex<double> sy = phasor(2 * M_PI * yi / h);
      std::complex<double> e = phasor(-2 * M_PI * us * yi / h);
      for (int j = 0; j < mus; ++j, e *= sy) kernr(i, j) = std::complex<float>(e);
      const double xi = x0 + (i - half) * step;
      const std::complex<double> sx = phasor(2 * M_PI * xi / w);
      e = 1.0;
      for (int v = 0; v < nvs; ++v, e *= sx) kernc(v, i) = std::complex<float>(e);
    }
    const Eigen::MatrixXf vals = (kernr * (band.block(ub - us, 0, mus, nvs) * kernc)).real();
    Eigen::Index bi, bj;
    vals.maxCoeff(&bi, &bj);
    best_y = y0 + (static_cast<int>(bi) - half) * step;
    best_x = x0 + (static_cast<int>(bj) - half) * step;
    if (values) *values = vals;
  }
};

/// Offset in [-0.5, 0.5] of a parabola's vertex through a, b, c (0 unless b is a maximum).
double parabola_offset(double a, double b, double c) {
  const double d = a - 2 * b + c;
  return d < 0 ? 0.5 * (a - c) / d : 0.0;
}

/// The shift (x, y) in px at the integer peak refined to 1/usf px: a x10 grid over +-1 px on the
/// lowest frequencies, then the final 1/usf grid over +-0.07 px on the whole band (the same grid
/// as one x100 pass over 1.5 px at a fraction of its cost), then a parabola on that grid.
cv::Point2d subpixel_peak(const BandDft& dft, int vb, cv::Point peak, int usf) {
  const int h = dft.h, w = dft.w, ub = dft.ub;
  double py = peak.y > h / 2 ? peak.y - h : peak.y;
  double px = peak.x > w / 2 ? peak.x - w : peak.x;
  double by = py, bx = px;
  if (usf <= 1) return {bx, by};
  const double coarse = usf >= 10 ? 0.1 : 1.0 / usf;
  const int uc = std::min(ub, std::max(4, h / 10)), vc = std::min(vb, std::max(4, w / 10));
  dft.evaluate(py, px, coarse, static_cast<int>(std::lround(1.0 / coarse)), uc, vc, by, bx,
               nullptr);
  if (usf <= 10) return {bx, by};
  const double fine = 1.0 / usf;
  const int half = static_cast<int>(std::ceil(0.07 / fine));
  Eigen::MatrixXf vals;
  double fy = by, fx = bx;
  dft.evaluate(by, bx, fine, half, ub, vb, fy, fx, &vals);
  // The coarse pass used only low frequencies; if the fine maximum sits on the window's
  // edge, the true peak lies beyond it: re-centre there and look again.
  for (int again = 0; again < 4; ++again) {
    const int ei = static_cast<int>(std::lround((fy - by) / fine)) + half;
    const int ej = static_cast<int>(std::lround((fx - bx) / fine)) + half;
    if (ei > 0 && ei < 2 * half && ej > 0 && ej < 2 * half) break;
    by = fy;
    bx = fx;
    dft.evaluate(by, bx, fine, half, ub, vb, fy, fx, &vals);
  }
  // Parabolic interpolation on the final grid removes its quantisation.
  const int ci = static_cast<int>(std::lround((fy - by) / fine)) + half;
  const int cj = static_cast<int>(std::lround((fx - bx) / fine)) + half;
  double oy = 0, ox = 0;
  if (ci > 0 && ci < vals.rows() - 1)
    oy = parabola_offset(vals(ci - 1, cj), vals(ci, cj), vals(ci + 1, cj));
  if (cj > 0 && cj < vals.cols() - 1)
    ox = parabola_offset(vals(ci, cj - 1), vals(ci, cj), vals(ci, cj + 1));
  return {fx + std::clamp(ox, -0.5, 0.5) * fine, fy + std::clamp(oy, -0.5, 0.5) * fine};
}

}  // namespace

namespace detail {

void forward_real_dft(const cv::Mat& f32, cv::Mat& half, bool measure_plans) {
  if (f32.empty() || f32.type() != CV_32F)
    throw std::invalid_argument("forward_real_dft: a non-empty CV_32F image is required");
  const int h = f32.rows, w = f32.cols;
  const PlanPair plans = plans_for(h, w, measure_plans);
  // The plans were made on FFTW-aligned contiguous arrays; new arrays must be alike.
  cv::Mat in = f32;
  if (!in.isContinuous() || fftwf_alignment_of(in.ptr<float>()) != 0) in = f32.clone();
  half.create(h, w / 2 + 1, CV_32FC2);
  if (fftwf_alignment_of(half.ptr<float>()) != 0)
    throw std::runtime_error("forward_real_dft: output buffer is not SIMD-aligned");
  fftwf_execute_dft_r2c(plans.forward, in.ptr<float>(),
                        reinterpret_cast<fftwf_complex*>(half.ptr<float>()));
}

}  // namespace detail

std::mutex& fftw_planner_mutex() {
  static std::mutex m;
  return m;
}

struct PhaseCorrelator::Impl {
  int h = 0, w = 0, wc = 0;
  PlanPair plans;
  FftwPtr<float> real;
  FftwPtr<fftwf_complex> spec_ref, spec_cur;
  cv::Mat window;
  cv::Rect roi;
  bool have_ref = false;
  double ref_std = 0;

  void ensure_size(int rows, int cols, double taper, bool measure) {
    if (rows == h && cols == w && real) return;
    h = rows;
    w = cols;
    wc = w / 2 + 1;
    plans = plans_for(h, w, measure);
    real.reset(fftwf_alloc_real(static_cast<size_t>(h) * w));
    spec_ref.reset(fftwf_alloc_complex(static_cast<size_t>(h) * wc));
    spec_cur.reset(fftwf_alloc_complex(static_cast<size_t>(h) * wc));
    window = taper_window(h, w, taper);
    have_ref = false;
  }

  // Zero mean, unit std (removes brightness and contrast), times the taper; then r2c.
  // Reads 8-bit, 16-bit or float regions in place (no converted copy).
  // Returns the std of the input region (0 = constant image).
  template <typename T>
  void load_rows(const cv::Mat& region, float m, float inv) {
    for (int y = 0; y < h; ++y) {
      const T* src = region.ptr<T>(y);
      const float* win = window.ptr<float>(y);
      float* dst = real.get() + static_cast<size_t>(y) * w;
      for (int x = 0; x < w; ++x) dst[x] = (static_cast<float>(src[x]) - m) * inv * win[x];
    }
  }
  double load_and_transform(const cv::Mat& region, fftwf_complex* spectrum) {
    cv::Scalar mean, stddev;
    cv::meanStdDev(region, mean, stddev);
    const double sd = stddev[0];
    const float m = static_cast<float>(mean[0]);
    const float inv = sd > 0 ? static_cast<float>(1.0 / sd) : 0.0f;
    switch (region.depth()) {
      case CV_8U:
        load_rows<std::uint8_t>(region, m, inv);
        break;
      case CV_16U:
        load_rows<std::uint16_t>(region, m, inv);
        break;
      case CV_32F:
        load_rows<float>(region, m, inv);
        break;
      default: {
        cv::Mat f;
        region.convertTo(f, CV_32F);
        load_rows<float>(f, m, inv);
      }
    }
    fftwf_execute_dft_r2c(plans.forward, real.get(), spectrum);
    return sd;
  }
};

PhaseCorrelator::PhaseCorrelator(PhaseCorrelationOptions options)
    : options_(options), impl_(std::make_unique<Impl>()) {
  if (options_.upsample_factor < 1)
    throw std::invalid_argument("phase correlation: upsample_factor must be >= 1");
  if (options_.taper_fraction < 0 || options_.taper_fraction > 0.5)
    throw std::invalid_argument("phase correlation: taper_fraction must be in [0, 0.5]");
  if (options_.band_fraction <= 0 || options_.band_fraction > 1)
    throw std::invalid_argument("phase correlation: band_fraction must be in (0, 1]");
}
PhaseCorrelator::~PhaseCorrelator() = default;
PhaseCorrelator::PhaseCorrelator(PhaseCorrelator&&) noexcept = default;
PhaseCorrelator& PhaseCorrelator::operator=(PhaseCorrelator&&) noexcept = default;

bool PhaseCorrelator::has_reference() const { return impl_->have_ref; }

void PhaseCorrelator::set_reference(const cv::Mat& reference, cv::Rect roi) {
  const cv::Rect r = detail::checked_roi(reference, roi, "reference");
  if (r.width < 8 || r.height < 8)
    throw std::invalid_argument("phase correlation: region must be at least 8x8 px");
  const cv::Mat region = reference(r);
  impl_->ensure_size(r.height, r.width, options_.taper_fraction, options_.measure_plans);
  impl_->roi = r;
  impl_->ref_std = impl_->load_and_transform(region, impl_->spec_ref.get());
  impl_->have_ref = true;
}

Registration PhaseCorrelator::estimate(const cv::Mat& reference, const cv::Mat& current,
                                       cv::Rect roi) {
  if (reference.size() != current.size())
    throw std::invalid_argument("phase correlation: reference and current differ in size");
  const auto t0 = std::chrono::steady_clock::now();
  set_reference(reference, roi);
  Registration r = estimate(current);
  r.elapsed_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

Registration PhaseCorrelator::estimate(const cv::Mat& current) {
  const auto t0 = std::chrono::steady_clock::now();
  if (!impl_->have_ref) throw std::logic_error("phase correlation: no reference set");
  Impl& m = *impl_;
  const cv::Rect r = detail::checked_roi(current, m.roi, "current");
  if (r != m.roi)
    throw std::invalid_argument(
        "phase correlation: current image does not contain the reference ROI");
  const cv::Mat region = current(r);

  Registration out;
  out.method = "phase";
  const cv::Point2d centre(r.x + (r.width - 1) / 2.0, r.y + (r.height - 1) / 2.0);
  auto finish = [&](Registration& res) -> Registration& {
    res.elapsed_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    return res;
  };
  if (m.ref_std <= 0) {
    out.reason = "reference region is constant";
    return finish(out);
  }
  const double cur_std = m.load_and_transform(region, m.spec_cur.get());
  if (cur_std <= 0) {
    out.reason = "current region is constant";
    return finish(out);
  }

  const int h = m.h, w = m.w, wc = m.wc;
  // Cross-power spectrum C = G F* / |G F*|^alpha, restricted to the band (eq. 5.31).
  const int cap = std::max(4, options_.max_band_frequencies);
  const int ub = std::clamp(static_cast<int>(std::floor(options_.band_fraction * h / 2.0)), 1, cap);
  const int vb = std::clamp(static_cast<int>(std::floor(options_.band_fraction * w / 2.0)), 1, cap);
  const auto* F = reinterpret_cast<const std::complex<float>*>(m.spec_ref.get());
  auto* G = reinterpret_cast<std::complex<float>*>(m.spec_cur.get());
  // The cross spectrum overwrites the current spectrum (it is not needed afterwards).
  const double energy =
      whiten_cross_spectrum(F, G, h, w, wc, ub, vb, static_cast<float>(options_.whitening_alpha));
  const double dc = G[0].real();
  // Keep the band of the cross spectrum for the sub-pixel DFT before c2r destroys it.
  const BandDft dft{keep_band(G, h, w, wc, ub, vb), h, w, ub};
  fftwf_execute_dft_c2r(m.plans.backward, m.spec_cur.get(), m.real.get());
  const SurfacePeak sp = surface_peak(cv::Mat(h, w, CV_32F, m.real.get()), dc, energy);
  const double significance = sp.significance;
  out.confidence = significance;
  if (!(significance >= options_.min_peak_significance)) {
    out.reason = "no significant correlation peak (significance " + detail::fmt(significance, 1) +
                 " < " + detail::fmt(options_.min_peak_significance, 1) +
                 "): noise or unrelated images";
    return finish(out);
  }
  const cv::Point2d shift = subpixel_peak(dft, vb, sp.peak, options_.upsample_factor);
  const double by = shift.y, bx = shift.x;
  if (std::abs(bx) > options_.max_shift_fraction * w ||
      std::abs(by) > options_.max_shift_fraction * h) {
    out.reason = "shift (" + detail::fmt(bx, 2) + ", " + detail::fmt(by, 2) +
                 ") px exceeds the unambiguous range of the region";
    return finish(out);
  }
  out.ok = true;
  out.H = cv::Matx33d(1, 0, bx, 0, 1, by, 0, 0, 1);  // eq. 3.24
  decompose_homography(out, centre);
  return finish(out);
}

}  // namespace semservo::vision
