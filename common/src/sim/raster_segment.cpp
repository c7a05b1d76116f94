#include "raster_segment.hpp"

#include <algorithm>
#include <cmath>
#include <opencv2/imgproc.hpp>

namespace semservo::sim {
namespace {

// Gaussian blur with exact variance also for sub-pixel sigma; anisotropic probes through a 2-D
// kernel; large sigma through an area-downsampled copy.
cv::Mat gauss_kernel(double s) {
  if (s < 0.8) {
    const double w = 0.5 * s * s;
    return (cv::Mat_<float>(3, 1) << float(w), float(1 - 2 * w), float(w));
  }
  const int r = static_cast<int>(std::ceil(3.5 * s));
  cv::Mat k(2 * r + 1, 1, CV_32F);
  double sum = 0;
  for (int i = -r; i <= r; ++i)
    sum += (k.at<float>(i + r) = float(std::exp(-0.5 * i * i / (s * s))));
  k /= sum;
  return k;
}

void blur(cv::Mat& img, double sa, double sb, double psi) {
  const double smax = std::max(sa, sb);
  if (smax < 0.02) return;
  if (smax > 6) {
    const int f = std::max(2, static_cast<int>(smax / 3));
    cv::Mat small;
    cv::resize(img, small, cv::Size(std::max(1, img.cols / f), std::max(1, img.rows / f)), 0, 0,
               cv::INTER_AREA);
    auto adj = [f](double s) {
      return std::sqrt(std::max(s * s - (f * f - 1) / 12.0 - f * f / 6.0, 0.09)) / f;
    };
    blur(small, adj(sa), adj(sb), psi);
    cv::resize(small, img, img.size(), 0, 0, cv::INTER_LINEAR);
    return;
  }
  if (std::abs(sa - sb) < 0.03 * smax) {
    const cv::Mat k = gauss_kernel(0.5 * (sa + sb));
    cv::sepFilter2D(img, img, -1, k, k, cv::Point(-1, -1), 0, cv::BORDER_REFLECT_101);
    return;
  }
  const int r = static_cast<int>(std::ceil(3.5 * smax));
  cv::Mat k(2 * r + 1, 2 * r + 1, CV_32F);
  const double c = std::cos(psi), s = std::sin(psi);
  const double va = std::max(sa * sa, 0.04), vb = std::max(sb * sb, 0.04);
  double sum = 0;
  for (int y = -r; y <= r; ++y)
    for (int x = -r; x <= r; ++x) {
      const double a = c * x + s * y, b = -s * x + c * y;
      sum += (k.at<float>(y + r, x + r) = float(std::exp(-0.5 * (a * a / va + b * b / vb))));
    }
  k /= sum;
  cv::filter2D(img, img, -1, k, cv::Point(-1, -1), 0, cv::BORDER_REFLECT_101);
}

// Probe blur for a surface at pole-piece distance d_mm: Gaussian in-focus probe (FWHM d0) in
// quadrature with the defocus disc 2*alpha*|dz| (disc of diameter b has sigma b/4); the
// residual astigmatism splits the focus into two line foci +-A/2 (Erasmus & Smith 1982).
LayerBlur layer_blur(const RenderJob& j, double d_mm) {
  const double dz_um = (d_mm - j.o.wd_mm) * 1e3;
  const double ax = j.astig_x_um - j.s.stigmator_x * 1.0, ay = j.astig_y_um - j.s.stigmator_y * 1.0;
  const double A = std::hypot(ax, ay);
  const double p = j.o.render_um;
  const double s0 = j.o.d0_nm * 1e-3 / 2.3548;
  auto sig = [&](double dz) {
    const double b = 2 * j.o.alpha * std::abs(dz);
    return std::sqrt(s0 * s0 + b * b / 16) / p;
  };
  LayerBlur lb;
  lb.sa = sig(dz_um + 0.5 * A);
  lb.sb = sig(dz_um - 0.5 * A);
  lb.psi = 0.5 * std::atan2(ay, ax);
  const double b = 2 * j.o.alpha * std::abs(dz_um);
  lb.dark = 1.0 / std::sqrt(1.0 + (b / j.dark_um) * (b / j.dark_um));
  return lb;
}

}  // namespace

void RasterSegments::begin_frame(const RenderJob& job) {
  job_ = &job;
  const SemSettings& s = job.s;
  W_ = s.out_w(), H_ = s.out_h();
  th_ = job.o.rotation_deg * kDeg;
  ct_ = std::cos(th_), st_ = std::sin(th_);
  // Render coordinates are raster pixels from the centre of raster pixel (scan_x, scan_y): frame
  // pixel (i, j) sits at (q i + c0, q j + c0), and the chamber position of render point (x, y)
  // is shift + pr R(th) (rx0 + x, ry0 + y).
  q_ = s.step();
  c0_ = 0.5 * (q_ - 1);
  pr_ = job.o.render_um;
  exx_ = pr_ * ct_, exy_ = pr_ * st_, eyx_ = -pr_ * st_, eyy_ = pr_ * ct_;
  const double rx0 = s.scan_x + 0.5 - 0.5 * s.width, ry0 = s.scan_y + 0.5 - 0.5 * s.height;
  ox_ = s.beam_shift_x_um + pr_ * (ct_ * rx0 - st_ * ry0);
  oy_ = s.beam_shift_y_um + pr_ * (st_ * rx0 + ct_ * ry0);

  // Blur per specimen layer and for the gripper.
  lb_.clear();
  for (double h : job.spec->layer_heights_um())
    lb_.push_back(layer_blur(job, job.specimen_wd_mm - (h + job.stage_z_um) * 1e-3));
  gb_ = LayerBlur{};
  if (job.has_gripper)
    gb_ = layer_blur(job, job.specimen_wd_mm - job.grip.height_mm + job.manip_z_um * 1e-3);
  const double cap = q_ * std::max(W_, H_) / 4.0 + 1;  // raster pixels
  double smin = 1e300;
  smax_ = 0;
  auto upd = [&](LayerBlur& b) {
    b.sa = std::min(b.sa, cap), b.sb = std::min(b.sb, cap);
    smin = std::min(smin, std::min(b.sa, b.sb));
    smax_ = std::max(smax_, std::max(b.sa, b.sb));
  };
  cb_.clear();
  for (double top_um : job.carried_top_um)
    cb_.push_back(layer_blur(job, job.specimen_wd_mm - top_um * 1e-3));
  for (auto& b : lb_) upd(b);
  if (job.has_gripper) upd(gb_);
  for (auto& b : cb_) upd(b);
  k_ = std::clamp(static_cast<int>(smin / 3.0), 1, 32);
  ref_ = LineState{};
  seg_j0_ = 0, seg_j1_ = -1;
  set_motion_margin(nullptr);
}

void RasterSegments::set_motion_margin(const std::vector<LineState>* all_lines) {
  motion_px_ = 8;
  if (all_lines && !all_lines->empty()) {
    const LineState& first = all_lines->front();
    double dev = 0;
    for (const LineState& L : *all_lines) {
      double a, b, c, d;
      to_px(L.spec_x_um - first.spec_x_um, L.spec_y_um - first.spec_y_um, a, b);
      to_px(L.grip_x_um - first.grip_x_um, L.grip_y_um - first.grip_y_um, c, d);
      dev = std::max({dev, std::abs(a), std::abs(b), std::abs(c), std::abs(d)});
    }
    motion_px_ = std::min(8.0, std::ceil(dev) + 1.0);
  }
  // Line-start jitter moves the samples by up to ~6 sigma more (raster px).
  const double jitter_px = 6 * job_->artefacts.jitter_px_rms * q_;
  m_ = static_cast<int>(std::ceil(3.5 * smax_ + motion_px_ + jitter_px + 2 * k_ + 2));
}

bool RasterSegments::displacement_fits(const LineState& L, double& sdx, double& sdy, double& gdx,
                                       double& gdy) const {
  gdx = gdy = 0;
  to_px(ref_.spec_x_um - L.spec_x_um, ref_.spec_y_um - L.spec_y_um, sdx, sdy);
  if (job_->has_gripper)
    to_px(ref_.grip_x_um - L.grip_x_um, ref_.grip_y_um - L.grip_y_um, gdx, gdy);
  return std::abs(sdx) < motion_px_ && std::abs(sdy) < motion_px_ && std::abs(gdx) < motion_px_ &&
         std::abs(gdy) < motion_px_;
}

void RasterSegments::render_line(const LineState& L, int j, float* clean) {
  double sdx, sdy, gdx, gdy;
  const bool fits = displacement_fits(L, sdx, sdy, gdx, gdy) && j >= seg_j0_ && j < seg_j1_;
  if (!fits) {
    build_segment(j, std::min(H_, j + std::max(1, 512 / q_)), L);  // <= 512 raster rows
    sdx = sdy = gdx = gdy = 0;
  }
  // Line-start jitter: the whole line's samples land L.jitter_px frame px off along x.
  const double jx = L.jitter_px * q_;
  sample_row(spec_, sdx + jx, sdy, j, clean, false);
  if (job_->has_gripper) sample_row(grip_, gdx + jx, gdy, j, clean, true);
}

void RasterSegments::build_segment(int ja, int jb, const LineState& r) {
  const RenderJob& job = *job_;
  const int q = q_, k = k_, m = m_;
  seg_j0_ = ja, seg_j1_ = jb, ref_ = r;
  // Grid point (u, v) <-> render coords (-m + u*k + (k-1)/2, q*ja - m + v*k + (k-1)/2).
  const double fi0 = -m + (k - 1) / 2.0, fj0 = q * ja - m + (k - 1) / 2.0;
  RasterGrid g;
  g.cols = static_cast<int>(std::ceil((q * W_ + 2.0 * m) / k)) + 2;
  g.rows = static_cast<int>(std::ceil((q * (jb - ja) + 2.0 * m) / k)) + 2;
  g.dux_um = exx_ * k, g.duy_um = exy_ * k, g.dvx_um = eyx_ * k, g.dvy_um = eyy_ * k;
  const double cx = ox_ + exx_ * fi0 + eyx_ * fj0, cy = oy_ + exy_ * fi0 + eyy_ * fj0;
  if (job.has_gripper) {
    RasterGrid gg = g;
    gg.x0_um = cx - r.grip_x_um, gg.y0_um = cy - r.grip_y_um;
    rasterize_gripper(job.grip, job.spec->texture(), gg, grip_cover_, grip_yield_, raster_scratch_,
                      job.spec->yield_factor(Material::silicon));
  }
  g.x0_um = cx - r.spec_x_um, g.y0_um = cy - r.spec_y_um;
  const cv::Mat* occlusion = job.has_gripper ? &grip_cover_ : nullptr;
  if (!job.carried.empty()) {
    RasterGrid gg = g;
    gg.x0_um = cx - r.grip_x_um, gg.y0_um = cy - r.grip_y_um;
    grip_cover_.copyTo(cover_);
    add_carried(gg);
    occlusion = &cover_;
  }
  job.spec->rasterize(g, layers_, occlusion, job.charge, raster_scratch_,
                      job.placed.empty() ? nullptr : &job.placed);
  spec_.create(g.rows, g.cols, CV_32F);
  spec_.setTo(0);
  // A raster k times coarser already blurs by its area sampling (k^2/12) and the bilinear
  // read-back (~k^2/6): remove that from the probe variance.
  auto rs = [&](double sg) {
    return k > 1 ? std::sqrt(std::max(sg * sg - k * k / 4.0, 0.0)) / k : sg;
  };
  for (std::size_t l = 0; l < layers_.size(); ++l) {
    blur(layers_[l], rs(lb_[l].sa), rs(lb_[l].sb), lb_[l].psi - th_);
    cv::scaleAdd(layers_[l], lb_[l].dark, spec_, spec_);
  }
  if (job.contrast_k != 1.0) {
    // Contrast about the segment's mean signal (the SE2 background keeps the mean).
    const double mu = cv::mean(spec_)[0];
    spec_.convertTo(spec_, CV_32F, job.contrast_k, mu * (1 - job.contrast_k));
  }
  if (job.has_gripper) {
    blur(grip_yield_, rs(gb_.sa), rs(gb_.sb), gb_.psi - th_);
    grip_ = grip_yield_ * gb_.dark;
    if (!job.carried.empty()) grip_ += carried_;
  }
}

void RasterSegments::add_carried(const RasterGrid& gg) {
  const RenderJob& job = *job_;
  const int k = k_;
  auto rs = [&](double sg) {
    return k > 1 ? std::sqrt(std::max(sg * sg - k * k / 4.0, 0.0)) / k : sg;
  };
  carried_.create(gg.rows, gg.cols, CV_32F);
  carried_.setTo(0);
  for (std::size_t i = 0; i < job.carried.size(); ++i) {
    job.spec->rasterize_placed(gg, {job.carried[i]}, part_cover_, part_yield_, raster_scratch_);
    // Between the fingers a part is seen; under a finger (never, for a part the jaws hold) not.
    part_yield_ = part_yield_.mul(1.0 - grip_cover_);
    cover_ += part_cover_.mul(1.0 - cover_);
    const LayerBlur& b = cb_[i];
    blur(part_yield_, rs(b.sa), rs(b.sb), b.psi - th_);
    cv::scaleAdd(part_yield_, b.dark, carried_, carried_);
  }
}

void RasterSegments::sample_row(const cv::Mat& S, double dxp, double dyp, int j, float* out,
                                bool add) const {
  const int q = q_, k = k_, m = m_;
  // Frame pixel (i, j), displaced by (dx, dy) raster px: render (q i + c0 + dx, q j + c0 + dy)
  // -> grid (u, v).
  const double v = (q * (j - seg_j0_) + c0_ + dyp + m - (k - 1) / 2.0) / k;
  const int v0 = std::clamp(static_cast<int>(std::floor(v)), 0, S.rows - 2);
  const auto fv = static_cast<float>(std::clamp(v - v0, 0.0, 1.0));
  const float* r0 = S.ptr<float>(v0);
  const float* r1 = S.ptr<float>(v0 + 1);
  const double u0 = (c0_ + dxp + m - (k - 1) / 2.0) / k, du = static_cast<double>(q) / k;
  for (int i = 0; i < W_; ++i) {
    const double u = u0 + i * du;
    const int ui = std::clamp(static_cast<int>(u), 0, S.cols - 2);
    const auto fu = static_cast<float>(u - ui);
    const float a = r0[ui] + fu * (r0[ui + 1] - r0[ui]);
    const float b = r1[ui] + fu * (r1[ui + 1] - r1[ui]);
    const float val = a + fv * (b - a);
    out[i] = add ? out[i] + val : val;
  }
}

}  // namespace semservo::sim

namespace semservo::sim {

float RasterSegments::sample_point(const LineState& L, double x, double y) {
  double sdx, sdy, gdx, gdy;
  const int j = std::clamp(static_cast<int>(std::floor(y)), 0, std::max(0, H_ - 1));
  if (!(displacement_fits(L, sdx, sdy, gdx, gdy) && j >= seg_j0_ && j < seg_j1_)) {
    // A beam going up the field (a flyback) gets the rows above it too, not one segment a row.
    const int rows = std::max(1, 512 / q_);
    const int j0 = j < seg_j0_ ? std::max(0, j - 3 * rows / 4) : j;
    build_segment(j0, std::min(H_, j0 + rows), L);
    sdx = sdy = gdx = gdy = 0;
  }
  float v = read_point(spec_, x + sdx, y + sdy);
  if (job_->has_gripper) v += read_point(grip_, x + gdx, y + gdy);
  return v;
}

float RasterSegments::read_point(const cv::Mat& S, double x, double y) const {
  // Render point (x, y) -> grid (u, v), as sample_row maps frame pixels.
  const int k = k_, m = m_;
  const double u = (x + m - (k - 1) / 2.0) / k;
  const double v = (y - q_ * seg_j0_ + m - (k - 1) / 2.0) / k;
  const int u0 = std::clamp(static_cast<int>(std::floor(u)), 0, S.cols - 2);
  const int v0 = std::clamp(static_cast<int>(std::floor(v)), 0, S.rows - 2);
  const auto fu = static_cast<float>(std::clamp(u - u0, 0.0, 1.0));
  const auto fv = static_cast<float>(std::clamp(v - v0, 0.0, 1.0));
  const float* r0 = S.ptr<float>(v0);
  const float* r1 = S.ptr<float>(v0 + 1);
  const float a = r0[u0] + fu * (r0[u0 + 1] - r0[u0]);
  const float b = r1[u0] + fu * (r1[u0 + 1] - r1[u0]);
  return a + fv * (b - a);
}

}  // namespace semservo::sim
