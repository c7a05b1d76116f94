#include "semservo/sim/specimen.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

#include "semservo/sim/random.hpp"

namespace semservo::sim {

SpecimenKind specimen_from_name(const std::string& n) {
  if (n == "gold_on_carbon") return SpecimenKind::gold_on_carbon;
  if (n == "chessboard") return SpecimenKind::chessboard;
  if (n == "microparts") return SpecimenKind::microparts;
  if (n == "gripper_over_parts") return SpecimenKind::gripper_over_parts;
  if (n == "sio2_charging") return SpecimenKind::sio2_charging;
  if (n == "handling") return SpecimenKind::handling;
  throw std::invalid_argument("specimen '" + n +
                              "' is not one of gold_on_carbon, chessboard, microparts, "
                              "gripper_over_parts, sio2_charging, handling");
}

std::string specimen_name(SpecimenKind k) {
  switch (k) {
    case SpecimenKind::gold_on_carbon:
      return "gold_on_carbon";
    case SpecimenKind::chessboard:
      return "chessboard";
    case SpecimenKind::microparts:
      return "microparts";
    case SpecimenKind::gripper_over_parts:
      return "gripper_over_parts";
    case SpecimenKind::sio2_charging:
      return "sio2_charging";
    case SpecimenKind::handling:
      return "handling";
  }
  return "?";
}

// ---------------------------------------------------------------------------------------------
// Texture bank

TextureBank::TextureBank(std::uint64_t seed, int tiles) {
  Rng rng(mix64(seed, 0x7E47ull));
  for (int t = 0; t < tiles; ++t) {
    cv::Mat spec(kN, kN, CV_32FC2, cv::Scalar(0, 0));
    for (int v = 0; v < kN; ++v) {
      for (int u = 0; u < kN; ++u) {
        const double fu = u < kN / 2 ? u : u - kN, fv = v < kN / 2 ? v : v - kN;
        const double f = std::hypot(fu, fv) / kCycles;
        // Log-normal band around kCycles cycles per tile: smooth, blob-like grains.
        const double a = f > 0 ? std::exp(-0.5 * std::pow(std::log(f) / 0.45, 2)) : 0.0;
        const double ph = 2 * M_PI * rng.uniform();
        spec.at<cv::Vec2f>(v, u) = cv::Vec2f(float(a * std::cos(ph)), float(a * std::sin(ph)));
      }
    }
    cv::Mat img;
    cv::dft(spec, img, cv::DFT_INVERSE | cv::DFT_SCALE);
    std::vector<cv::Mat> ch;
    cv::split(img, ch);
    cv::Scalar mean, sd;
    cv::meanStdDev(ch[0], mean, sd);
    ch[0] = (ch[0] - mean[0]) / sd[0];
    tiles_.push_back(ch[0].clone());
  }
  for (int o = 0; o < 64; ++o) {
    const double ang = 2 * M_PI * rng.uniform();
    xf_.push_back({std::cos(ang), std::sin(ang), kN * rng.uniform(), kN * rng.uniform()});
  }
}

void TextureBank::add_row(float* row, int n, double x0, double y0, double dx, double dy, int octave,
                          double lambda_um, float amp) const {
  const cv::Mat& tile = tiles_[static_cast<std::size_t>(octave) % tiles_.size()];
  const auto& x = xf_[static_cast<std::size_t>(octave) % xf_.size()];
  const double inv_s = (kN / kCycles) / lambda_um;  // tile px per um
  const double tx = (x[0] * x0 - x[1] * y0) * inv_s + x[2];
  const double ty = (x[1] * x0 + x[0] * y0) * inv_s + x[3];
  const double ix = (x[0] * dx - x[1] * dy) * inv_s, iy = (x[1] * dx + x[0] * dy) * inv_s;
  constexpr double kFix = 16777216.0;  // 2^24: 8 integer bits wrap the 256-px tile
  auto fixp = [](double v) {
    const double w = v - 256.0 * std::floor(v / 256.0);
    return static_cast<std::uint32_t>(static_cast<std::int64_t>(w * kFix));
  };
  std::uint32_t fx = fixp(tx), fy = fixp(ty);
  const auto sx = static_cast<std::uint32_t>(static_cast<std::int64_t>(std::llround(ix * kFix)));
  const auto sy = static_cast<std::uint32_t>(static_cast<std::int64_t>(std::llround(iy * kFix)));
  const float* base = tile.ptr<float>(0);
  for (int i = 0; i < n; ++i, fx += sx, fy += sy) {
    const std::uint32_t x0i = fx >> 24, y0i = fy >> 24;
    const std::uint32_t x1i = (x0i + 1) & 255u, y1i = (y0i + 1) & 255u;
    const float ax = static_cast<float>((fx >> 8) & 0xFFFFu) * (1.0f / 65536.0f);
    const float ay = static_cast<float>((fy >> 8) & 0xFFFFu) * (1.0f / 65536.0f);
    const float* r0 = base + (y0i << 8);
    const float* r1 = base + (y1i << 8);
    const float top = r0[x0i] + ax * (r0[x1i] - r0[x0i]);
    const float bot = r1[x0i] + ax * (r1[x1i] - r1[x0i]);
    row[i] += amp * (top + ay * (bot - top));
  }
}

float TextureBank::sample(double x, double y, int octave, double lambda_um) const {
  float v = 0;
  add_row(&v, 1, x, y, 0, 0, octave, lambda_um, 1.0f);
  return v;
}

namespace {

double smoothstep(double e0, double e1, double x) {
  const double t = std::clamp((x - e0) / (e1 - e0), 0.0, 1.0);
  return t * t * (3 - 2 * t);
}

// The grid `f` times coarser than g over the same area, one cell wider on each side: its cell
// (c, r) centre sits at the centre of g's f x f block (c, r).
RasterGrid coarser(const RasterGrid& g, int f) {
  RasterGrid c = g;
  c.cols = g.cols / f + 2;
  c.rows = g.rows / f + 2;
  const double centre = (f - 1) / 2.0;
  c.x0_um = g.x0_um + centre * (g.dux_um + g.dvx_um);
  c.y0_um = g.y0_um + centre * (g.duy_um + g.dvy_um);
  c.dux_um *= f, c.duy_um *= f, c.dvx_um *= f, c.dvy_um *= f;
  return c;
}

// Fills out (CV_32F, g.rows x g.cols) with base * (1 + fractal texture), alias-free: octaves
// shorter than 2 px are dropped (their mean is zero), octaves under 8 px are sampled per pixel,
// 8-32 px on a 2x, 32-256 px on a 4x and longer ones on a 16x coarser grid, then interpolated.
void fill_background(const TextureBank& tex, const RasterGrid& g, const FractalTexture& t,
                     float base, cv::Mat& out, RasterScratch& scratch) {
  out.create(g.rows, g.cols, CV_32F);
  out.setTo(0);
  const double p = g.pixel_um();
  double norm = 0;
  for (int k = 0; k < t.octaves; ++k)
    norm += std::pow(t.lambda_min_um * std::pow(2.07, k), 2 * t.hurst);
  norm = std::sqrt(norm);
  // The coarser grids, each zeroed when an octave first lands on it.
  struct Coarse {
    RasterGrid grid;
    int factor;
    cv::Mat& sum;
    bool used = false;
  };
  Coarse mid{coarser(g, 2), 2, scratch.mid};        // octaves of 8-32 px
  Coarse coarse{coarser(g, 4), 4, scratch.coarse};  // octaves of 32-256 px
  Coarse far{coarser(g, 16), 16, scratch.far};      // octaves of 256 px and more
  auto add_octave = [&](const RasterGrid& grid, cv::Mat& sum, int id, double lam, float amp) {
    for (int r = 0; r < grid.rows; ++r)
      tex.add_row(sum.ptr<float>(r), grid.cols, grid.x0_um + r * grid.dvx_um,
                  grid.y0_um + r * grid.dvy_um, grid.dux_um, grid.duy_um, id, lam, amp);
  };
  for (int k = 0; k < t.octaves; ++k) {
    const double lam = t.lambda_min_um * std::pow(2.07, k);
    const double w = smoothstep(2.0, 4.0, lam / p);
    if (w <= 0) continue;
    const auto amp = static_cast<float>(t.amp * w * std::pow(lam, t.hurst) / norm);
    const int id = t.first_octave_id + k;
    if (lam < 8 * p) {
      add_octave(g, out, id, lam, amp);
      continue;
    }
    // Octaves much longer than the field are smooth across it: a 16x coarser grid suffices.
    Coarse& c = lam < 32 * p ? mid : lam >= 256 * p ? far : coarse;
    if (!c.used) {
      c.sum.create(c.grid.rows, c.grid.cols, CV_32F);
      c.sum.setTo(0);
      c.used = true;
    }
    add_octave(c.grid, c.sum, id, lam, amp);
  }
  for (const Coarse* c : {&coarse, &far, &mid}) {
    if (!c->used) continue;
    cv::resize(c->sum, scratch.up, cv::Size(c->grid.cols * c->factor, c->grid.rows * c->factor), 0,
               0, cv::INTER_LINEAR);
    out += scratch.up(cv::Rect(0, 0, g.cols, g.rows));
  }
  out.convertTo(out, CV_32F, base, base);
  cv::max(out, 0.0, out);
}

struct Inverse {
  double a, b, c, d, x0, y0;  // raster (col,row) = M^-1 (P - P0)
  explicit Inverse(const RasterGrid& g) : x0(g.x0_um), y0(g.y0_um) {
    const double det = g.dux_um * g.dvy_um - g.dvx_um * g.duy_um;
    a = g.dvy_um / det, b = -g.dvx_um / det, c = -g.duy_um / det, d = g.dux_um / det;
  }
  void apply(double x, double y, double& col, double& row) const {
    col = a * (x - x0) + b * (y - y0);
    row = c * (x - x0) + d * (y - y0);
  }
};

void bbox_um(const RasterGrid& g, double margin, double& xmin, double& ymin, double& xmax,
             double& ymax) {
  xmin = ymin = 1e300, xmax = ymax = -1e300;
  for (int i = 0; i < 4; ++i) {
    const double c = (i & 1) ? g.cols : -1, r = (i & 2) ? g.rows : -1;
    const double x = g.x0_um + c * g.dux_um + r * g.dvx_um,
                 y = g.y0_um + c * g.duy_um + r * g.dvy_um;
    xmin = std::min(xmin, x), xmax = std::max(xmax, x), ymin = std::min(ymin, y),
    ymax = std::max(ymax, y);
  }
  xmin -= margin, ymin -= margin, xmax += margin, ymax += margin;
}

// Gold particle populations: radius classes, coverage per class.
constexpr int kClasses = 6;
constexpr double kR0Um = 0.008;
constexpr double kClassCover[kClasses] = {0.035, 0.045, 0.045, 0.035, 0.03, 0.02};
constexpr double kPresence = 0.55;
// Classes with radius >= 0.5 px are drawn, 0.2-0.5 px splatted, smaller ones enter as a mean.
constexpr double kSplatMin = 0.2;
constexpr float kGoldYield = 0.95f, kCarbonYield = 0.30f;
// Mean of the secant-law brightening 1/cos^0.8 over a hemispherical cap (see docs).
constexpr double kCapMean = 1.0 / 0.6;

double class_radius_um(int c) { return kR0Um * static_cast<double>(1 << c); }
double class_cell_um(int c) {
  static const std::array<double, kClasses> cell = [] {
    std::array<double, kClasses> t{};
    for (int i = 0; i < kClasses; ++i)
      t[i] = class_radius_um(i) * std::sqrt(M_PI * kPresence / kClassCover[i]);
    return t;
  }();
  return cell[static_cast<std::size_t>(c)];
}

// kGoldYield / cos(theta)^0.8 on a spherical cap, tabulated on rho^2 = (d/R)^2 (cos^2 = 1 - rho^2,
// clamped at cos = 0.2 where the SE escape saturates).
double secant_lut(double rho2) {
  static const std::array<float, 1026> lut = [] {
    std::array<float, 1026> t{};
    for (std::size_t i = 0; i < t.size(); ++i)
      t[i] = static_cast<float>(kGoldYield *
                                std::pow(std::max(1.0 - std::min(i / 1024.0, 1.0), 0.04), -0.4));
    return t;
  }();
  const double x = rho2 * 1024.0;
  const auto i = static_cast<std::size_t>(x);
  const double f = x - static_cast<double>(i);
  return lut[i] + f * (lut[i + 1] - lut[i]);
}

struct Particle {
  double x, y, r;
};
// Presence of a class's particles follows a 40 um-scale density field (clusters and sparse
// regions), evaluated at the cell centre.
double presence(const TextureBank& tex, int c, std::int64_t i, std::int64_t j) {
  const double L = class_cell_um(c);
  const float n =
      tex.sample((static_cast<double>(i) + 0.5) * L, (static_cast<double>(j) + 0.5) * L, 40, 40.0);
  return std::clamp(kPresence + 0.45 * n, 0.03, 1.0);
}

// The particle of cell (i, j) of class c, given the cell's presence probability q. One 64-bit
// hash per cell supplies presence, jitter and radius (16 bits each).
bool particle_in_cell(std::uint64_t seed, int c, std::int64_t i, std::int64_t j, double q,
                      Particle& p) {
  const double L = class_cell_um(c);
  const std::uint64_t h = mix64(
      seed + static_cast<std::uint64_t>(c) * 0x9E3779B97F4A7C15ull +
      mix64(static_cast<std::uint64_t>(i) * 0xD1B54A32D192ED03ull ^ static_cast<std::uint64_t>(j)));
  constexpr double k16 = 1.0 / 65536.0;
  if (static_cast<double>(h & 0xFFFFu) * k16 >= q) return false;
  p.x = (static_cast<double>(i) + static_cast<double>((h >> 16) & 0xFFFFu) * k16) * L;
  p.y = (static_cast<double>(j) + static_cast<double>((h >> 32) & 0xFFFFu) * k16) * L;
  p.r = class_radius_um(c) * (0.7 + 0.6 * static_cast<double>(h >> 48) * k16);
  return true;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Specimen

Specimen::Specimen(SpecimenKind kind, std::uint64_t seed, double beam_kv, double part_thickness_um)
    : kind_(kind), seed_(seed), tex_(seed) {
  set_beam_kv(beam_kv);
  switch (kind) {
    case SpecimenKind::gold_on_carbon:
    case SpecimenKind::chessboard:
      layer_heights_ = {0.0};
      break;
    case SpecimenKind::microparts:
    case SpecimenKind::gripper_over_parts:
      layer_heights_ = {0.0, 2.5, 20.0};
      break;
    case SpecimenKind::sio2_charging:
      layer_heights_ = {0.0, 2.5};
      break;
    case SpecimenKind::handling:
      layer_heights_ = {0.0, part_thickness_um};
      break;
  }
}

double se_yield_universal(double e_kev, double e_max_kev) {
  const double x = std::max(e_kev, 1e-3) / e_max_kev;
  return 1.11 * std::pow(x, -0.35) * (1 - std::exp(-2.3 * std::pow(x, 1.35)));
}

double se_yield_emax_kev(Material m) {
  switch (m) {
    case Material::carbon:
      return 0.3;
    case Material::silicon:
      return 0.25;
    case Material::gold:
      return 0.8;
    case Material::sio2:
      return 0.4;
  }
  return 0.3;
}

void Specimen::set_beam_kv(double kv) {
  // Edge brightening comes from the interaction volume meeting a side wall; it widens with kV.
  edge_um_ = 0.008 + 0.0015 * kv;
  kv_ = kv;
  for (int m = 0; m < 4; ++m) {
    const double em = se_yield_emax_kev(static_cast<Material>(m));
    // Exactly 1 at the reference voltage, so the preset's images there are unchanged.
    yield_k_[static_cast<std::size_t>(m)] =
        kv == ref_kv_
            ? 1.0f
            : static_cast<float>(se_yield_universal(kv, em) / se_yield_universal(ref_kv_, em));
  }
}

double kanaya_okayama_range_um(Material m, double e_kev) {
  struct Z {
    double A, Z, rho;
  };
  static constexpr Z kMat[4] = {
      {12.01, 6, 2.0}, {28.09, 14, 2.33}, {196.97, 79, 19.3}, {20.03, 10, 2.2}};
  const Z& z = kMat[static_cast<int>(m)];
  return 0.0276 * z.A * std::pow(std::max(e_kev, 0.1), 1.67) / (std::pow(z.Z, 0.889) * z.rho);
}

double pixel_contrast_share(double pixel_um, double spread_um, double f_se2) {
  const double p2 = pixel_um * pixel_um;
  const double w = p2 / (p2 + spread_um * spread_um);
  return 1.0 - f_se2 * (1.0 - w);
}

double Specimen::se2_spread_um(double kv) const {
  switch (kind_) {
    case SpecimenKind::gold_on_carbon:
      return std::min(0.3 * kanaya_okayama_range_um(Material::gold, kv), 0.03);
    case SpecimenKind::sio2_charging:
      return 0.3 * kanaya_okayama_range_um(Material::sio2, kv);
    default:
      return 0.3 * kanaya_okayama_range_um(Material::silicon, kv);
  }
}

double Specimen::se2_fraction() const {
  double eta = 0.17;
  switch (kind_) {
    case SpecimenKind::gold_on_carbon:
      eta = 0.48;
      break;
    case SpecimenKind::chessboard:
      eta = 0.3;
      break;
    case SpecimenKind::sio2_charging:
      eta = 0.15;
      break;
    default:
      break;
  }
  return 2 * eta / (1 + 2 * eta);
}

void Specimen::set_yield_reference_kv(double kv) {
  ref_kv_ = kv;
  set_beam_kv(kv_);
}

void Specimen::raster_particles(const RasterGrid& g, cv::Mat& out) const {
  const double p = g.pixel_um();
  const float au_k = yield_factor(Material::gold);
  const Inverse inv(g);
  for (int c = 0; c < kClasses; ++c) {
    const double rc = class_radius_um(c);
    if (rc / p < kSplatMin) continue;  // merged into the background mean
    const double L = class_cell_um(c);
    double xmin, ymin, xmax, ymax;
    bbox_um(g, 1.3 * rc + p, xmin, ymin, xmax, ymax);
    const auto i0 = static_cast<std::int64_t>(std::floor(xmin / L)),
               i1 = static_cast<std::int64_t>(std::floor(xmax / L));
    const auto j0 = static_cast<std::int64_t>(std::floor(ymin / L)),
               j1 = static_cast<std::int64_t>(std::floor(ymax / L));
    const bool splat = rc / p < 0.5;
    std::vector<float> q_row(static_cast<std::size_t>(i1 - i0 + 1));
    for (std::int64_t j = j0; j <= j1; ++j) {
      // Presence for the whole row of cells in one texture pass.
      std::fill(q_row.begin(), q_row.end(), 0.0f);
      tex_.add_row(q_row.data(), static_cast<int>(q_row.size()),
                   (static_cast<double>(i0) + 0.5) * L, (static_cast<double>(j) + 0.5) * L, L, 0,
                   40, 40.0, 1.0f);
      for (std::int64_t i = i0; i <= i1; ++i) {
        Particle pt;
        const double q =
            std::clamp(kPresence + 0.45 * q_row[static_cast<std::size_t>(i - i0)], 0.03, 1.0);
        if (!particle_in_cell(seed_, c, i, j, q, pt)) continue;
        double pc, pr;
        inv.apply(pt.x, pt.y, pc, pr);
        const double R = pt.r / p;
        if (splat) {
          // Sub-pixel particle: its area fraction and mean yield, split bilinearly over the four
          // nearest pixels, so it neither aliases nor vanishes.
          const int ci = static_cast<int>(std::floor(pc)), ri = static_cast<int>(std::floor(pr));
          const float fx = static_cast<float>(pc - ci), fy = static_cast<float>(pr - ri);
          const auto area = static_cast<float>(M_PI * R * R);
          const float w[4] = {(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy};
          for (int k = 0; k < 4; ++k) {
            const int cc = ci + (k & 1), rr = ri + (k >> 1);
            if (cc < 0 || rr < 0 || cc >= g.cols || rr >= g.rows) continue;
            float& v = out.at<float>(rr, cc);
            const float a = std::min(1.0f, area * w[k]);
            v = v * (1 - a) + a * static_cast<float>(kGoldYield * kCapMean) * au_k;
          }
          continue;
        }
        const int c0 = std::max(0, static_cast<int>(std::floor(pc - R - 1)));
        const int c1 = std::min(g.cols - 1, static_cast<int>(std::ceil(pc + R + 1)));
        const int r0 = std::max(0, static_cast<int>(std::floor(pr - R - 1)));
        const int r1 = std::min(g.rows - 1, static_cast<int>(std::ceil(pr + R + 1)));
        const double edge_px = edge_um_ / p;
        const float Rf = static_cast<float>(R), R2o = static_cast<float>((R + 0.5) * (R + 0.5));
        const float inv_R2 = static_cast<float>(1.0 / (R * R));
        const float inv_edge = static_cast<float>(1.0 / std::max(edge_px, 0.5));
        const float edge_gain = static_cast<float>(0.5 * kGoldYield * std::min(1.0, edge_px / 0.5));
        // Small discs: the 1-px coverage ramp misstates the area and point samples of the secant
        // law miss its mean, so rescale the footprint to pi R^2 and use the cap's mean yield.
        const bool small = R < 1.5;
        float scale = 1.0f;
        if (small) {
          float sum = 0;
          for (int r = r0; r <= r1; ++r)
            for (int cc = c0; cc <= c1; ++cc) {
              const auto dx = static_cast<float>(cc - pc), dy = static_cast<float>(r - pr);
              const float d2 = dx * dx + dy * dy;
              if (d2 < R2o) sum += std::min(Rf - std::sqrt(d2) + 0.5f, 1.0f);
            }
          if (sum > 0) scale = static_cast<float>(M_PI * R * R) / sum;
        }
        const auto y_small = static_cast<float>(kGoldYield * kCapMean) * au_k;
        for (int r = r0; r <= r1; ++r) {
          float* row = out.ptr<float>(r);
          const auto dy = static_cast<float>(r - pr);
          for (int cc = c0; cc <= c1; ++cc) {
            const auto dx = static_cast<float>(cc - pc);
            const float d2 = dx * dx + dy * dy;
            if (d2 >= R2o) continue;
            const float d = std::sqrt(d2);
            const float cov = std::min((Rf - d + 0.5f) * scale, 1.0f);
            float y = y_small;
            if (!small) {
              // Secant law on the spherical cap (n = 0.8 for gold), plus the edge term where the
              // interaction volume leaves through the rim.
              y = static_cast<float>(secant_lut(std::min(d2 * inv_R2, 1.0f)));
              const float e = std::max(Rf - d, 0.0f) * inv_edge;
              if (e < 10) y += edge_gain * std::exp(-e);
              y *= au_k;
            }
            row[cc] = row[cc] * (1 - cov) + cov * y;
          }
        }
      }
    }
  }
}

void Specimen::raster_chessboard(const RasterGrid& g, cv::Mat& out) const {
  // Blocks of 160 um chessboards (square size 2, 5, 10 or 20 um by block) separated by 40 um
  // silicon lanes: gold on silicon like the FEMTO-ST calibration rig (thesis fig. 4.9).
  const double p = g.pixel_um();
  const double pitch = 200, inner = 160, lane = 20;
  const double edge = std::max(0.1, edge_um_ * 5);  // thin film: wider SE2 rim
  static constexpr double kSizes[4] = {2, 5, 10, 20};
  const float au = 0.95f * yield_factor(Material::gold);
  double last_bx = 1e300, last_by = 1e300, s = 10;
  for (int r = 0; r < g.rows; ++r) {
    float* row = out.ptr<float>(r);
    double x = g.x0_um + r * g.dvx_um, y = g.y0_um + r * g.dvy_um;
    for (int c = 0; c < g.cols; ++c, x += g.dux_um, y += g.duy_um) {
      const double bx = std::floor(x / pitch), by = std::floor(y / pitch);
      const double xb = x - bx * pitch - lane, yb = y - by * pitch - lane;
      if (bx != last_bx || by != last_by) {
        last_bx = bx, last_by = by;
        s = kSizes[mix64(seed_, static_cast<std::uint64_t>(static_cast<std::int64_t>(bx) * 7919 +
                                                           static_cast<std::int64_t>(by))) &
                   3];
      }
      double signed_d;  // + inside gold, um
      const double din = std::min(std::min(xb, inner - xb), std::min(yb, inner - yb));
      if (din <= 0) {
        signed_d = din;  // in a lane (silicon)
      } else {
        const double fx = xb / s, fy = yb / s;
        const double ax = fx - std::floor(fx), ay = fy - std::floor(fy);
        const bool gold =
            ((static_cast<long>(std::floor(fx)) + static_cast<long>(std::floor(fy))) & 1) == 0;
        double d = std::min(std::min(ax, 1 - ax), std::min(ay, 1 - ay)) * s;
        d = std::min(d, din);
        signed_d = gold ? d : -d;
      }
      const double cov = std::clamp(signed_d / p + 0.5, 0.0, 1.0);
      if (cov > 0) {
        const double e = std::max(signed_d, 0.0) / edge;
        const double yg = au * (1 + (e < 12 ? 0.6 * std::exp(-e) : 0.0));
        row[c] = static_cast<float>(row[c] * (1 - cov) + cov * yg);
      }
    }
  }
}

void Specimen::parts_in(double xmin, double ymin, double xmax, double ymax,
                        std::vector<Part>& out) const {
  // Small parts 6 x 6 x 2.5 um on a jittered 24 um lattice; large 10 x 100 x 20 um parts on a
  // 220 um lattice (only for the microparts presets; SiO2 uses small ones).
  struct Cls {
    double pitch, hw, hh, presence, jitter, max_rot;
    int layer;
  };
  std::vector<Cls> cls = {{24, 3, 3, 0.7, 6, 0.2, 1}};
  if (kind_ != SpecimenKind::sio2_charging) cls.push_back({220, 5, 50, 0.6, 40, 0.3, 2});
  for (std::size_t k = 0; k < cls.size(); ++k) {
    const Cls& c = cls[k];
    const double m = std::max(c.hw, c.hh) * 1.5 + c.jitter;
    const auto i0 = static_cast<std::int64_t>(std::floor((xmin - m) / c.pitch));
    const auto i1 = static_cast<std::int64_t>(std::floor((xmax + m) / c.pitch));
    const auto j0 = static_cast<std::int64_t>(std::floor((ymin - m) / c.pitch));
    const auto j1 = static_cast<std::int64_t>(std::floor((ymax + m) / c.pitch));
    for (std::int64_t j = j0; j <= j1; ++j)
      for (std::int64_t i = i0; i <= i1; ++i) {
        const std::uint64_t h =
            mix64(seed_ + 31 * k, static_cast<std::uint64_t>(i), static_cast<std::uint64_t>(j));
        if (hash_unit(mix64(h, 1)) >= c.presence) continue;
        Part pt;
        pt.cx = (i + 0.5) * c.pitch + c.jitter * (2 * hash_unit(mix64(h, 2)) - 1);
        pt.cy = (j + 0.5) * c.pitch + c.jitter * (2 * hash_unit(mix64(h, 3)) - 1);
        const double a = c.max_rot * (2 * hash_unit(mix64(h, 4)) - 1);
        pt.c = std::cos(a), pt.s = std::sin(a), pt.hw = c.hw, pt.hh = c.hh, pt.layer = c.layer;
        out.push_back(pt);
      }
  }
}

void Specimen::raster_parts(const RasterGrid& g, std::vector<cv::Mat>& layers, double charge,
                            RasterScratch& scratch) const {
  double xmin, ymin, xmax, ymax;
  bbox_um(g, g.pixel_um(), xmin, ymin, xmax, ymax);
  std::vector<Part> parts;
  parts_in(xmin, ymin, xmax, ymax, parts);
  std::stable_sort(parts.begin(), parts.end(),
                   [](const Part& a, const Part& b) { return a.layer < b.layer; });
  raster_part_list(g, parts, layers, charge, scratch, nullptr);
}

std::vector<Specimen::Part> Specimen::to_parts(const std::vector<PlacedPart>& placed, int layer) {
  std::vector<Part> out;
  for (const PlacedPart& q : placed)
    out.push_back({q.x_um, q.y_um, std::cos(q.rotation_rad), std::sin(q.rotation_rad), q.half_um,
                   q.half_um, layer, q.id});
  return out;
}

void Specimen::rasterize_placed(const RasterGrid& g, const std::vector<PlacedPart>& parts,
                                cv::Mat& coverage, cv::Mat& yield, RasterScratch& scratch) const {
  coverage.create(g.rows, g.cols, CV_32F);
  coverage.setTo(0);
  std::vector<cv::Mat> layers(1);
  layers[0].create(g.rows, g.cols, CV_32F);
  layers[0].setTo(0);
  raster_part_list(g, to_parts(parts, 0), layers, 0, scratch, &coverage);
  yield = layers[0];
}

void Specimen::raster_part_list(const RasterGrid& g, const std::vector<Part>& parts,
                                std::vector<cv::Mat>& layers, double charge, RasterScratch& scratch,
                                cv::Mat* coverage) const {
  const double p = g.pixel_um();
  const Inverse inv(g);
  const bool oxide = kind_ == SpecimenKind::sio2_charging;
  const double edge = std::max(0.05, edge_um_ * 15);  // tall walls: broad SE2 rim
  const float top_yield =
      oxide ? static_cast<float>(0.75 * (1 + 0.8 * charge)) * yield_factor(Material::sio2)
            : 0.55f * yield_factor(Material::silicon);
  const double gain = oxide ? 0.6 : 1.2;
  FractalTexture ft{0.05, 10, 0.3, oxide ? 0.06 : 0.08, 20};
  for (const Part& pt : parts) {
    // Part's raster bounding box.
    const double ext = std::abs(pt.hw * pt.c) + std::abs(pt.hh * pt.s) + std::abs(pt.hw * pt.s) +
                       std::abs(pt.hh * pt.c);
    double pc, pr;
    inv.apply(pt.cx, pt.cy, pc, pr);
    const double ext_px = ext / p + 2;
    const int c0 = std::max(0, static_cast<int>(pc - ext_px)),
              c1 = std::min(g.cols - 1, static_cast<int>(pc + ext_px));
    const int r0 = std::max(0, static_cast<int>(pr - ext_px)),
              r1 = std::min(g.rows - 1, static_cast<int>(pr + ext_px));
    if (c0 > c1 || r0 > r1) continue;
    RasterGrid sub = g;
    sub.x0_um = g.x0_um + c0 * g.dux_um + r0 * g.dvx_um;
    sub.y0_um = g.y0_um + c0 * g.duy_um + r0 * g.dvy_um;
    sub.cols = c1 - c0 + 1, sub.rows = r1 - r0 + 1;
    if (pt.tex_id >= 0) {
      // A movable part keeps its look wherever it lies and however it turns: its texture is
      // drawn in its own frame (each part at its own place in the texture).
      const double X = sub.x0_um - pt.cx, Y = sub.y0_um - pt.cy;
      sub.x0_um = pt.c * X + pt.s * Y + 1000.0 * (pt.tex_id + 1);
      sub.y0_um = -pt.s * X + pt.c * Y;
      sub.dux_um = pt.c * g.dux_um + pt.s * g.duy_um,
      sub.duy_um = -pt.s * g.dux_um + pt.c * g.duy_um;
      sub.dvx_um = pt.c * g.dvx_um + pt.s * g.dvy_um,
      sub.dvy_um = -pt.s * g.dvx_um + pt.c * g.dvy_um;
    }
    cv::Mat top;
    fill_background(tex_, sub, ft, top_yield, top, scratch);
    for (int r = r0; r <= r1; ++r) {
      double x = g.x0_um + c0 * g.dux_um + r * g.dvx_um, y = g.y0_um + c0 * g.duy_um + r * g.dvy_um;
      const float* trow = top.ptr<float>(r - r0);
      for (int c = c0; c <= c1; ++c, x += g.dux_um, y += g.duy_um) {
        const double lx = pt.c * (x - pt.cx) + pt.s * (y - pt.cy);
        const double ly = -pt.s * (x - pt.cx) + pt.c * (y - pt.cy);
        const double d = std::min(pt.hw - std::abs(lx), pt.hh - std::abs(ly));  // + inside
        const double cov = std::clamp(d / p + 0.5, 0.0, 1.0);
        if (cov <= 0) continue;
        const double yv =
            trow[c - c0] * (1 + gain * std::exp(-std::max(d, 0.0) / std::max(edge, 0.5 * p)) *
                                    std::min(1.0, edge / (0.5 * p)));
        for (std::size_t k = 0; k < layers.size(); ++k)
          layers[k].at<float>(r, c) *= static_cast<float>(1 - cov);
        layers[static_cast<std::size_t>(pt.layer)].at<float>(r, c) += static_cast<float>(cov * yv);
        if (coverage) {
          float& cv_ = coverage->at<float>(r, c);
          cv_ = static_cast<float>(cv_ + cov * (1 - cv_));
        }
      }
    }
  }
}

void Specimen::rasterize(const RasterGrid& g, std::vector<cv::Mat>& layers,
                         const cv::Mat* occlusion, double charge, RasterScratch& scratch,
                         const std::vector<PlacedPart>* placed) const {
  layers.resize(layer_heights_.size());
  for (std::size_t k = 1; k < layers.size(); ++k) {
    layers[k].create(g.rows, g.cols, CV_32F);
    layers[k].setTo(0);
  }
  const double p = g.pixel_um();
  switch (kind_) {
    case SpecimenKind::gold_on_carbon: {
      // Carbon film: fractal grain from 10 nm up; sub-pixel gold particles enter as their mean.
      fill_background(tex_, g, {0.006, 16, 0.25, 0.35, 0},
                      kCarbonYield * yield_factor(Material::carbon), layers[0], scratch);
      double f_sub = 0;
      for (int c = 0; c < kClasses; ++c)
        if (class_radius_um(c) / p < kSplatMin) f_sub += kClassCover[c];
      if (f_sub > 0)
        layers[0] =
            layers[0] * (1 - f_sub) + f_sub * kGoldYield * kCapMean * yield_factor(Material::gold);
      raster_particles(g, layers[0]);
      break;
    }
    case SpecimenKind::chessboard:
      fill_background(tex_, g, {0.02, 12, 0.3, 0.06, 10}, 0.45f * yield_factor(Material::silicon),
                      layers[0], scratch);
      raster_chessboard(g, layers[0]);
      break;
    case SpecimenKind::microparts:
    case SpecimenKind::gripper_over_parts:
    case SpecimenKind::sio2_charging:
      fill_background(tex_, g, {0.02, 12, 0.3, 0.07, 30}, 0.40f * yield_factor(Material::silicon),
                      layers[0], scratch);
      raster_parts(g, layers, charge, scratch);
      break;
    case SpecimenKind::handling:
      // The microparts' silicon substrate; the parts are where the handling model put them.
      fill_background(tex_, g, {0.02, 12, 0.3, 0.07, 30}, 0.40f * yield_factor(Material::silicon),
                      layers[0], scratch);
      if (placed) raster_part_list(g, to_parts(*placed, 1), layers, charge, scratch, nullptr);
      break;
  }
  if (occlusion && !occlusion->empty())
    for (auto& l : layers) l = l.mul(1.0 - *occlusion);
}

double Specimen::height_um(double x, double y) const {
  switch (kind_) {
    case SpecimenKind::gold_on_carbon: {
      double h = 0;
      for (int c = 0; c < kClasses; ++c) {
        const double L = class_cell_um(c);
        const auto i = static_cast<std::int64_t>(std::floor(x / L)),
                   j = static_cast<std::int64_t>(std::floor(y / L));
        for (std::int64_t dj = -1; dj <= 1; ++dj)
          for (std::int64_t di = -1; di <= 1; ++di) {
            Particle pt;
            if (!particle_in_cell(seed_, c, i + di, j + dj, presence(tex_, c, i + di, j + dj), pt))
              continue;
            const double d2 = (x - pt.x) * (x - pt.x) + (y - pt.y) * (y - pt.y);
            if (d2 < pt.r * pt.r) h = std::max(h, std::sqrt(pt.r * pt.r - d2));
          }
      }
      return h;
    }
    case SpecimenKind::chessboard: {
      RasterGrid g{x, y, 1e-4, 0, 0, 1e-4, 1, 1};
      cv::Mat m(1, 1, CV_32F, cv::Scalar(0));
      raster_chessboard(g, m);
      return m.at<float>(0, 0) > 0.5f ? 0.1 : 0.0;  // 100 nm gold film
    }
    case SpecimenKind::handling:
      return 0;  // the substrate; the parts move (World::true_height_map_um adds them)
    default: {
      std::vector<Part> parts;
      parts_in(x, y, x, y, parts);
      double h = 0;
      for (const Part& pt : parts) {
        const double lx = pt.c * (x - pt.cx) + pt.s * (y - pt.cy);
        const double ly = -pt.s * (x - pt.cx) + pt.c * (y - pt.cy);
        if (std::abs(lx) <= pt.hw && std::abs(ly) <= pt.hh)
          h = std::max(h, layer_heights_[static_cast<std::size_t>(pt.layer)]);
      }
      return h;
    }
  }
}

void rasterize_gripper(const GripperGeometry& gg, const TextureBank& tex, const RasterGrid& g,
                       cv::Mat& coverage, cv::Mat& yield, RasterScratch& scratch,
                       float yield_scale) {
  coverage.create(g.rows, g.cols, CV_32F);
  yield.create(g.rows, g.cols, CV_32F);
  coverage.setTo(0);
  yield.setTo(0);
  const double p = g.pixel_um();
  cv::Mat tx;
  fill_background(tex, g, {0.05, 12, 0.3, 0.1, 50}, 0.6f * yield_scale, tx, scratch);
  const double edge = 0.5;
  // Two fingers along +y from the tips, separated by the opening along x; the tips taper.
  const double inner_l = gg.tip_x_um - 0.5 * gg.opening_um,
               inner_r = gg.tip_x_um + 0.5 * gg.opening_um;
  for (int r = 0; r < g.rows; ++r) {
    double x = g.x0_um + r * g.dvx_um, y = g.y0_um + r * g.dvy_um;
    float* cr = coverage.ptr<float>(r);
    float* yr = yield.ptr<float>(r);
    const float* t = tx.ptr<float>(r);
    for (int c = 0; c < g.cols; ++c, x += g.dux_um, y += g.duy_um) {
      const double ly = y - gg.tip_y_um;
      if (ly < -p || ly > gg.finger_length_um + p) continue;
      const double w = gg.finger_width_um * std::min(1.0, 0.5 + ly / 200.0);
      double d;
      if (x < gg.tip_x_um)
        d = std::min(inner_l - x, x - (inner_l - w));
      else
        d = std::min(x - inner_r, inner_r + w - x);
      d = std::min(d, std::min(ly, gg.finger_length_um - ly));
      const double cov = std::clamp(d / p + 0.5, 0.0, 1.0);
      if (cov <= 0) continue;
      cr[c] = static_cast<float>(cov);
      yr[c] = static_cast<float>(cov * t[c] *
                                 (1 + 0.8 * std::exp(-std::max(d, 0.0) / std::max(edge, 0.5 * p)) *
                                          std::min(1.0, edge / (0.5 * p))));
    }
  }
}

}  // namespace semservo::sim
