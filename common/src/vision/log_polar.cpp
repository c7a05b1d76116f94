// Rotation and scale from the log-polar Fourier magnitude (thesis eq. 5.34-5.37), then
// translation by phase correlation, then refinement of the whole motion on the images.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <map>
#include <string>

#include <Eigen/Dense>
#include <opencv2/imgproc.hpp>

#include "registration_engines.hpp"
#include "registration_internal.hpp"
#include "semservo/vision/registration.hpp"

namespace semservo::vision {
namespace {

cv::Matx33d to33(const cv::Mat& m23) {
  cv::Mat d;
  m23.convertTo(d, CV_64F);
  return cv::Matx33d(d.at<double>(0, 0), d.at<double>(0, 1), d.at<double>(0, 2), d.at<double>(1, 0),
                     d.at<double>(1, 1), d.at<double>(1, 2), 0, 0, 1);
}

cv::Mat to23(const cv::Matx33d& H) {
  return (cv::Mat_<double>(2, 3) << H(0, 0), H(0, 1), H(0, 2), H(1, 0), H(1, 1), H(1, 2));
}

bool smooth_235(int n) {
  if (n < 1) return false;
  for (int p : {2, 3, 5})
    while (n % p == 0) n /= p;
  return n == 1;
}

double wrap_deg(double a) {
  while (a > 180) a -= 360;
  while (a <= -180) a += 360;
  return a;
}

/// dst(x, y) = src(M (x, y, 1)) by bilinear interpolation at the exact position, the border
/// replicated. cv::warpAffine rounds positions to 1/32 px: on a near-pure translation every pixel
/// rounds alike, and a Gauss-Newton iteration then steps back and forth across that grid.
void warp_bilinear(const cv::Mat& src, const cv::Matx33d& M, cv::Size size, cv::Mat& dst) {
  dst.create(size, CV_32F);
  const float xmax = static_cast<float>(src.cols - 1), ymax = static_cast<float>(src.rows - 1);
  const float m00 = static_cast<float>(M(0, 0)), m10 = static_cast<float>(M(1, 0));
  const size_t step = src.step1();
  for (int y = 0; y < size.height; ++y) {
    const float bx = static_cast<float>(M(0, 1) * y + M(0, 2));
    const float by = static_cast<float>(M(1, 1) * y + M(1, 2));
    float* out = dst.ptr<float>(y);
    for (int x = 0; x < size.width; ++x) {
      const float sx = std::clamp(bx + m00 * x, 0.0f, xmax);
      const float sy = std::clamp(by + m10 * x, 0.0f, ymax);
      const int ix = std::min(static_cast<int>(sx), src.cols - 2);
      const int iy = std::min(static_cast<int>(sy), src.rows - 2);
      const float fx = sx - ix, fy = sy - iy;
      const float* p = src.ptr<float>(iy) + ix;
      const float top = p[0] + fx * (p[1] - p[0]);
      const float bottom = p[step] + fx * (p[step + 1] - p[step]);
      out[x] = top + fy * (bottom - top);
    }
  }
}

/// Aligns a current image onto a reference (template) by inverse-compositional Gauss-Newton
/// (Baker and Matthews, IJCV 56(3), 2004) on the criterion of ECC (Evangelidis and Psarakis, PAMI
/// 30(10), 2008): the residual after the best gain and offset, so brightness and contrast do
/// not matter. The template's gradients are computed once per reference; each iteration costs
/// one warp of the current image and one pass over the pixels.
class Aligner {
 public:
  /// t: the reference region, CV_32F. Smoothed as ECC smooths (5x5 Gaussian).
  void set_template(const cv::Mat& t) {
    cv::GaussianBlur(t, t_, cv::Size(5, 5), 0, 0);
    sums_.clear();
    cv::Sobel(t_, gx_, CV_32F, 1, 0, 1, 0.5);  // central differences
    cv::Sobel(t_, gy_, CV_32F, 0, 1, 1, 0.5);
  }

  /// Refines H (reference region px -> current region px, 3x3 affine) in place. affine: six
  /// parameters, else rotation and translation (the scale of H is kept). False when the motion
  /// leaves too little overlap or the iteration does not settle (H unchanged then).
  bool align(const cv::Mat& current, cv::Matx33d& H, bool affine) const {
    cv::Mat cur;
    cv::GaussianBlur(current, cur, cv::Size(5, 5), 0, 0);
    // Template pixels whose image under H (and a little more) stays inside the current image.
    double move = 0;
    for (const cv::Point2d c :
         {cv::Point2d(0, 0), cv::Point2d(t_.cols - 1, 0), cv::Point2d(0, t_.rows - 1),
          cv::Point2d(t_.cols - 1, t_.rows - 1)}) {
      const cv::Vec3d p = H * cv::Vec3d(c.x, c.y, 1);
      move = std::max({move, std::abs(p[0] - c.x), std::abs(p[1] - c.y)});
    }
    const int m = (static_cast<int>(std::ceil(move)) + 3 + 3) / 4 * 4;  // cached per 4 px
    const cv::Rect R(m, m, t_.cols - 2 * m, t_.rows - 2 * m);
    if (R.width < 24 || R.height < 24) return false;
    const int n = affine ? 6 : 3;
    const cv::Point2d c((t_.cols - 1) / 2.0, (t_.rows - 1) / 2.0);
    const Sums& s = template_sums(R, c, n);
    const Eigen::LDLT<Eigen::MatrixXd> solver(s.hessian);
    if (solver.info() != Eigen::Success) return false;
    cv::Matx33d G = H;
    cv::Mat warped;
    for (int it = 0; it < 30; ++it) {
      const cv::Matx33d M = G * cv::Matx33d(1, 0, R.x, 0, 1, R.y, 0, 0, 1);
      warp_bilinear(cur, M, R.size(), warped);
      const Eigen::VectorXd b = steepest_descent(warped, R, c, n, s);
      if (!b.allFinite()) return false;
      const Eigen::VectorXd dp = solver.solve(b);
      // The increment D (template px, about c); the warp becomes G D^-1 (inverse composition).
      cv::Matx33d D;
      if (affine) {
        D = cv::Matx33d(1 + dp(2), dp(3), dp(0), dp(4), 1 + dp(5), dp(1), 0, 0, 1);
      } else {
        const double ct = std::cos(dp(2)), st = std::sin(dp(2));
        D = cv::Matx33d(ct, -st, dp(0), st, ct, dp(1), 0, 0, 1);
      }
      const cv::Matx33d C(1, 0, c.x, 0, 1, c.y, 0, 0, 1);
      G = G * (C * D * C.inv()).inv();
      const double radius = std::hypot(c.x, c.y);
      double step = std::hypot(dp(0), dp(1));
      for (int k = 2; k < n; ++k) step = std::max(step, std::abs(dp(k)) * radius);
      if (!std::isfinite(step) || step > 0.25 * std::min(R.width, R.height)) return false;
      // Near the optimum the iteration converges quadratically: measured on rotation pairs and
      // drift frames, the step after one of s px is below 0.02 s. A step under 0.05 px leaves
      // under 0.001 px (0.0003 deg at 200 px from the centre); no further warp is paid for.
      if (step < 0.05) {
        H = G;
        return true;
      }
    }
    return false;
  }

 private:
  struct Sums {
    Eigen::MatrixXd hessian;
    Eigen::VectorXd sd, sd_t;  // sum of each steepest-descent image, and of it times T
    double t = 0, tt = 0, count = 0;
  };

  // The steepest-descent images at template pixel (x, y) about c: dT/dp of the increment.
  static void sd_at(float gx, float gy, float xc, float yc, int n, float* sd) {
    sd[0] = gx;
    sd[1] = gy;
    if (n == 3) {
      sd[2] = -yc * gx + xc * gy;
    } else {
      sd[2] = xc * gx;
      sd[3] = yc * gx;
      sd[4] = xc * gy;
      sd[5] = yc * gy;
    }
  }

  /// The template's sums over R (the Hessian among them), cached per margin: a drift sequence
  /// asks for a handful of margins.
  const Sums& template_sums(cv::Rect R, cv::Point2d c, int n) const {
    const int key = R.x * 8 + n;
    const auto it = sums_.find(key);
    if (it != sums_.end()) return it->second;
    Eigen::MatrixXd hs = Eigen::MatrixXd::Zero(n, n);
    Eigen::VectorXd sd = Eigen::VectorXd::Zero(n), sdt = Eigen::VectorXd::Zero(n);
    double st = 0, stt = 0;
    float v[6];
    for (int y = R.y; y < R.br().y; ++y) {
      const float* t = t_.ptr<float>(y);
      const float* gx = gx_.ptr<float>(y);
      const float* gy = gy_.ptr<float>(y);
      const float yc = static_cast<float>(y - c.y);
      double hr[6][6] = {}, sr[6] = {}, srt[6] = {};
      for (int x = R.x; x < R.br().x; ++x) {
        sd_at(gx[x], gy[x], static_cast<float>(x - c.x), yc, n, v);
        for (int i = 0; i < n; ++i) {
          sr[i] += v[i];
          srt[i] += static_cast<double>(v[i]) * t[x];
          for (int j = 0; j <= i; ++j) hr[i][j] += static_cast<double>(v[i]) * v[j];
        }
        st += t[x];
        stt += static_cast<double>(t[x]) * t[x];
      }
      for (int i = 0; i < n; ++i) {
        sd(i) += sr[i];
        sdt(i) += srt[i];
        for (int j = 0; j <= i; ++j) hs(i, j) += hr[i][j];
      }
    }
    Sums s;
    s.hessian = hs.selfadjointView<Eigen::Lower>();
    s.sd = sd;
    s.sd_t = sdt;
    s.t = st;
    s.tt = stt;
    s.count = static_cast<double>(R.area());
    return sums_.emplace(key, std::move(s)).first->second;
  }

  /// sum SD (a I + b - T) with a, b the least-squares gain and offset of I onto T.
  Eigen::VectorXd steepest_descent(const cv::Mat& warped, cv::Rect R, cv::Point2d c, int n,
                                   const Sums& s) const {
    double sdi[6] = {};
    double si = 0, sii = 0, sit = 0;
    for (int y = 0; y < R.height; ++y) {
      const float* I = warped.ptr<float>(y);
      const float* t = t_.ptr<float>(y + R.y) + R.x;
      const float* gx = gx_.ptr<float>(y + R.y) + R.x;
      const float* gy = gy_.ptr<float>(y + R.y) + R.x;
      const double yc = y + R.y - c.y, x0 = R.x - c.x;
      // Per row: sum gx I, gy I, x gx I, x gy I; the steepest-descent sums follow from them.
      double a = 0, b = 0, xa = 0, xb = 0, ri = 0, rii = 0, rit = 0;
      for (int x = 0; x < R.width; ++x) {
        const double i = I[x], gi = gx[x] * i, hi = gy[x] * i;
        a += gi;
        b += hi;
        xa += x * gi;
        xb += x * hi;
        ri += i;
        rii += i * i;
        rit += i * t[x];
      }
      xa += x0 * a;  // sum (x - c.x) gx I
      xb += x0 * b;
      sdi[0] += a;
      sdi[1] += b;
      if (n == 3) {
        sdi[2] += -yc * a + xb;
      } else {
        sdi[2] += xa;
        sdi[3] += yc * a;
        sdi[4] += xb;
        sdi[5] += yc * b;
      }
      si += ri;
      sii += rii;
      sit += rit;
    }
    const double N = s.count;
    const double var_i = sii - si * si / N;
    if (!(var_i > 0)) return Eigen::VectorXd::Constant(n, std::nan(""));
    const double a = (sit - si * s.t / N) / var_i;
    const double b = (s.t - a * si) / N;
    Eigen::VectorXd out(n);
    for (int k = 0; k < n; ++k) out(k) = a * sdi[k] + b * s.sd(k) - s.sd_t(k);
    return out;
  }

  mutable std::map<int, Sums> sums_;
  cv::Mat t_, gx_, gy_;
};

}  // namespace

namespace detail {

LogPolarSpectrum::LogPolarSpectrum(const LogPolarOptions& options,
                                   const PhaseCorrelationOptions& phase)
    : options_(options), measure_plans_(phase.measure_plans), lp_([&] {
        PhaseCorrelationOptions o = phase;
        o.measure_plans = false;  // one-off sizes: planning would cost more than it saves
        o.min_peak_significance = std::min(phase.min_peak_significance, 6.0);
        o.band_fraction = 1.0;
        o.max_shift_fraction = 0.5;
        return o;
      }()) {
  if (options_.angle_bins < 64) throw std::invalid_argument("log-polar: angle_bins must be >= 64");
}

// Centred Fourier magnitude of the Hann-windowed, standardised region, with the
// Reddy-Chatterji high-pass emphasis so that the low-frequency blob does not dominate, resampled
// on the log-polar grid (eq. 5.37): rows = angle over 360 deg, columns = log radius from col0.
cv::Mat LogPolarSpectrum::log_polar(const cv::Mat& region) {
  cv::Scalar mean, sd;
  cv::meanStdDev(region, mean, sd);
  const float m = static_cast<float>(mean[0]);
  const float inv = static_cast<float>(1.0 / (sd[0] > 0 ? sd[0] : 1.0));
  standard_.create(region.size(), CV_32F);
  for (int y = 0; y < region.rows; ++y) {
    const float* src = region.ptr<float>(y);
    const float* win = hann_.ptr<float>(y);
    float* dst = standard_.ptr<float>(y);
    for (int x = 0; x < region.cols; ++x) dst[x] = (src[x] - m) * inv * win[x];
  }
  forward_real_dft(standard_, half_, measure_plans_);
  // |F| on the full grid from the half spectrum (|F(-u, -v)| = |F(u, v)|), fftshifted, times the
  // emphasis.
  const int h = region.rows, w = region.cols, cx = w / 2, cy = h / 2, wc = half_.cols;
  shifted_.create(region.size(), CV_32F);
  for (int y = 0; y < h; ++y) {
    const cv::Vec2f* f = half_.ptr<cv::Vec2f>(y);
    const cv::Vec2f* g = half_.ptr<cv::Vec2f>((h - y) % h);
    const int yy = (y + cy) % h;
    float* dst = shifted_.ptr<float>(yy);
    const float* e = emphasis_.ptr<float>(yy);
    // Column x lands at (x + cx) mod w.
    for (int x = 0; x < wc; ++x) {
      const int xx = x + cx < w ? x + cx : x + cx - w;
      dst[xx] = std::sqrt(f[x][0] * f[x][0] + f[x][1] * f[x][1]) * e[xx];
    }
    for (int x = wc; x < w; ++x) {
      const cv::Vec2f v = g[w - x];
      const int xx = x + cx < w ? x + cx : x + cx - w;
      dst[xx] = std::sqrt(v[0] * v[0] + v[1] * v[1]) * e[xx];
    }
  }
  cv::Mat lp;
  cv::remap(shifted_, lp, map_x_, map_y_, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
  return lp;
}

void LogPolarSpectrum::set_reference(const cv::Mat& region) {
  if (region.cols < 32 || region.rows < 32)
    throw std::invalid_argument("log-polar: region must be at least 32x32 px");
  // The spectrum is computed when first needed: the rotation guard asks for it rarely.
  pending_ = region.clone();
  have_ref_ = true;
  ready_ = false;
}

void LogPolarSpectrum::prepare() {
  const cv::Mat& region = pending_;
  if (region.size() != size_) {
    size_ = region.size();
    cv::createHanningWindow(hann_, size_, CV_32F);
    emphasis_.create(size_, CV_32F);
    const int cx = size_.width / 2, cy = size_.height / 2;
    for (int y = 0; y < size_.height; ++y) {
      const double eta = (y - cy) / static_cast<double>(size_.height);
      float* e = emphasis_.ptr<float>(y);
      for (int x = 0; x < size_.width; ++x) {
        const double xi = (x - cx) / static_cast<double>(size_.width);
        const double X = std::cos(M_PI * xi) * std::cos(M_PI * eta);
        e[x] = static_cast<float>((1 - X) * (2 - X));
      }
    }
    const cv::Point2f centre(size_.width / 2.0f, size_.height / 2.0f);
    const double max_radius = 0.5 * std::min(size_.width, size_.height);
    const int nrho = std::min(size_.width, size_.height) / 2;  // 256 for 512 px
    klog_ = nrho / std::log(max_radius);                       // column = klog * ln(radius)
    // Drop radii below about 4 (DC, window), and a few more so that the band's width is a
    // product of 2, 3 and 5: a prime width (191 at 512 px) makes its transform 9x slower.
    int col0 = static_cast<int>(std::ceil(klog_ * std::log(4.0) - 1e-9));
    while (!smooth_235(nrho - col0)) ++col0;
    // The sample points of cv::warpPolar(WARP_POLAR_LOG) on the columns kept, computed once.
    const int bins = options_.angle_bins;
    map_x_.create(bins, nrho - col0, CV_32F);
    map_y_.create(bins, nrho - col0, CV_32F);
    const double kmag = std::log(max_radius) / nrho, kangle = 2 * M_PI / bins;
    for (int phi = 0; phi < bins; ++phi) {
      const double cp = std::cos(kangle * phi), sp = std::sin(kangle * phi);
      float* mx = map_x_.ptr<float>(phi);
      float* my = map_y_.ptr<float>(phi);
      for (int rho = col0; rho < nrho; ++rho) {
        const double r = static_cast<float>(std::exp(rho * kmag) - 1.0);
        mx[rho - col0] = static_cast<float>(r * cp + centre.x);
        my[rho - col0] = static_cast<float>(r * sp + centre.y);
      }
    }
  }
  lp_.set_reference(log_polar(region));
  ready_ = true;
}

RotationScale LogPolarSpectrum::estimate(const cv::Mat& region) {
  if (!have_ref_) throw std::logic_error("log-polar: no reference set");
  if (region.size() != pending_.size())
    throw std::invalid_argument("log-polar: reference and current differ in size");
  if (!ready_) prepare();
  RotationScale out;
  const Registration rs = lp_.estimate(log_polar(region));
  out.confidence = rs.confidence;
  if (!rs.ok) {
    out.reason = "log-polar spectrum: " + rs.reason;
    return out;
  }
  // A rotation of the image by theta rotates its magnitude spectrum by theta (eq. 5.36); on the
  // polar grid that is a shift along the angle rows. Image growth by s shrinks the spectrum.
  out.ok = true;
  out.rotation_deg = -rs.dy_px * 360.0 / options_.angle_bins;
  out.scale = std::exp(-rs.dx_px / klog_);
  return out;
}

struct LogPolarEngine::Impl {
  Impl(const LogPolarOptions& o, const PhaseCorrelationOptions& p)
      : options(o), phase(p), spectrum(o, p), full(p), coarse([&] {
          PhaseCorrelationOptions c = p;
          c.measure_plans = false;  // small: planning would cost more than it saves
          return c;
        }()) {}
  LogPolarOptions options;
  PhaseCorrelationOptions phase;
  LogPolarSpectrum spectrum;
  PhaseCorrelator full;    ///< translation after derotation, at full resolution
  PhaseCorrelator coarse;  ///< the same on the region reduced by `factor` (the half-turn check)
  int factor = 1;
  Aligner aligner;
  cv::Mat ref;  ///< the reference region, CV_32F
  cv::Rect roi;
  bool have_ref = false, prepared = false;

  /// The best of the two half-turn candidates (rotation theta or theta + 180 deg, scale s):
  /// H_rs * T(translation), by phase correlation of the derotated current at `f` times less
  /// resolution. ok false when neither correlates.
  bool derotate(const cv::Mat& cur, double theta, double s, int f, cv::Matx33d& H,
                double& confidence) {
    PhaseCorrelator& pc = f == 1 ? full : coarse;
    cv::Mat small = cur;
    if (f > 1) cv::resize(cur, small, ref_size(f), 0, 0, cv::INTER_AREA);
    // Region px -> reduced px: x' = (x + 0.5) / f - 0.5.
    const double o = 0.5 / f - 0.5;
    const cv::Matx33d S(1.0 / f, 0, o, 0, 1.0 / f, o, 0, 0, 1);
    const cv::Point2f cr((ref.cols - 1) / 2.0f, (ref.rows - 1) / 2.0f);
    bool found = false;
    for (double cand : {theta, theta + 180.0}) {
      const cv::Matx33d Hrs = to33(cv::getRotationMatrix2D(cr, wrap_deg(cand), s));
      cv::Mat derot;
      cv::warpAffine(small, derot, to23(S * Hrs * S.inv()), small.size(),
                     cv::INTER_LINEAR | cv::WARP_INVERSE_MAP, cv::BORDER_REFLECT);
      const Registration t = pc.estimate(derot);
      if (t.ok && (!found || t.confidence > confidence)) {
        found = true;
        confidence = t.confidence;
        H = Hrs * cv::Matx33d(1, 0, f * t.dx_px, 0, 1, f * t.dy_px, 0, 0, 1);
      }
    }
    return found;
  }

  cv::Size ref_size(int f) const { return cv::Size(ref.cols / f, ref.rows / f); }

  void prepare() {
    const int side = std::min(ref.cols, ref.rows);
    factor = side >= 512 ? 4 : side >= 256 ? 2 : 1;
    if (ref.cols % factor || ref.rows % factor) factor = 1;
    if (factor > 1) {
      cv::Mat small;
      cv::resize(ref, small, ref_size(factor), 0, 0, cv::INTER_AREA);
      coarse.set_reference(small);
    }
    full.set_reference(ref);
    if (options.refine_ecc) aligner.set_template(ref);
    prepared = true;
  }
};

LogPolarEngine::LogPolarEngine(const LogPolarOptions& options, const PhaseCorrelationOptions& phase)
    : impl_(std::make_unique<Impl>(options, phase)) {}
LogPolarEngine::~LogPolarEngine() = default;
LogPolarEngine::LogPolarEngine(LogPolarEngine&&) noexcept = default;
LogPolarEngine& LogPolarEngine::operator=(LogPolarEngine&&) noexcept = default;

void LogPolarEngine::set_reference(const cv::Mat& reference, cv::Rect roi) {
  const cv::Rect r = checked_roi(reference, roi, "reference");
  if (r.width < 32 || r.height < 32)
    throw std::invalid_argument("log-polar: region must be at least 32x32 px");
  Impl& m = *impl_;
  m.ref = to_float(reference, r).clone();
  m.roi = r;
  m.spectrum.set_reference(m.ref);
  m.have_ref = true;
  m.prepared = false;  // the translation and refinement state follow on the first frame
}

RotationScale LogPolarEngine::rotation_scale(const cv::Mat& region) {
  if (!impl_->have_ref) throw std::logic_error("log-polar: no reference set");
  return impl_->spectrum.estimate(region);
}

Registration LogPolarEngine::estimate(const cv::Mat& current) {
  const auto t0 = std::chrono::steady_clock::now();
  Impl& m = *impl_;
  if (!m.have_ref) throw std::logic_error("log-polar: no reference set");
  const cv::Rect r = checked_roi(current, m.roi, "current");
  Registration out;
  out.method = "logpolar";
  auto finish = [&](Registration& res) -> Registration& {
    res.elapsed_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    return res;
  };
  const cv::Mat cur = to_float(current, r);
  const RotationScale rs = m.spectrum.estimate(cur);
  if (!rs.ok) {
    out.confidence = rs.confidence;
    out.reason = rs.reason;
    return finish(out);
  }
  const double theta = rs.rotation_deg;
  const double s = rs.scale;
  const double max_s = m.options.max_scale_change;
  if (s > max_s || s < 1.0 / max_s) {
    out.reason = "scale change " + fmt(s, 3) + " outside the allowed range";
    return finish(out);
  }
  if (!m.prepared) m.prepare();
  // The magnitude spectrum is symmetric: theta and theta + 180 deg both fit; translation phase
  // correlation decides. With the refinement to follow, a coarse correlation is enough to decide
  // and to start it; without it (or when the coarse one finds nothing), full resolution.
  // The rotation-only refinement keeps the scale it starts from: 1 then (as ECC's Euclidean
  // motion), the spectrum's scale otherwise.
  const bool refine = m.options.refine_ecc;
  const bool affine = std::abs(s - 1.0) > 0.002;
  const double s0 = refine && !affine ? 1.0 : s;
  cv::Matx33d H_roi;
  double confidence = 0;
  const bool coarse =
      refine && m.factor > 1 && m.derotate(cur, theta, s0, m.factor, H_roi, confidence);
  if (!coarse && !m.derotate(cur, theta, s0, 1, H_roi, confidence)) {
    out.reason = "translation after derotation: no significant correlation peak";
    return finish(out);
  }
  out.confidence = confidence;
  if (refine) {
    cv::Matx33d refined = H_roi;
    if (m.aligner.align(cur, refined, affine)) {
      H_roi = refined;
    } else if (coarse && !m.derotate(cur, theta, s0, 1, H_roi, confidence)) {
      out.reason = "translation after derotation: no significant correlation peak";
      return finish(out);
    }
  }
  const cv::Matx33d T(1, 0, r.x, 0, 1, r.y, 0, 0, 1);
  out.ok = true;
  out.H = T * H_roi * T.inv();
  decompose_homography(out, cv::Point2d(r.x + (r.width - 1) / 2.0, r.y + (r.height - 1) / 2.0));
  return finish(out);
}

}  // namespace detail

Registration register_log_polar(const cv::Mat& reference, const cv::Mat& current, cv::Rect roi,
                                const LogPolarOptions& options,
                                const PhaseCorrelationOptions& phase) {
  const auto t0 = std::chrono::steady_clock::now();
  const cv::Rect r = detail::checked_roi(reference, roi, "reference");
  detail::checked_roi(current, r, "current");
  if (reference.size() != current.size())
    throw std::invalid_argument("log-polar: reference and current differ in size");
  detail::LogPolarEngine engine(options, phase);
  engine.set_reference(reference, r);
  Registration out = engine.estimate(current);
  out.elapsed_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

}  // namespace semservo::vision
