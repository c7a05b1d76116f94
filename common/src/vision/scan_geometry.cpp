#include "semservo/vision/scan_geometry.hpp"

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace semservo::vision {
namespace {

double percentile(const cv::Mat& f, double q) {
  std::vector<double> v(f.begin<double>(), f.end<double>());
  auto it = v.begin() + static_cast<std::ptrdiff_t>(q * static_cast<double>(v.size() - 1));
  std::nth_element(v.begin(), it, v.end());
  return *it;
}

/// A profile's sub-pixel crossing of the mid level: where, and rising (+1) or falling (-1).
struct Crossing {
  double x, polarity;
};

/// Sub-pixel crossings of `mid` by the profile p where it steps by at least `step` across 3 px.
void crossings(const std::vector<double>& p, double mid, double step, std::vector<Crossing>& out) {
  out.clear();
  const int n = static_cast<int>(p.size());
  for (int c = 0; c + 1 < n; ++c) {
    const double a = p[c] - mid, b = p[c + 1] - mid;
    if (!(a < 0 ? b >= 0 : b < 0)) continue;
    const double swing = p[std::min(c + 2, n - 1)] - p[std::max(c - 1, 0)];
    if (std::abs(swing) < step || (swing > 0) != (b > a)) continue;
    out.push_back({c + a / (a - b), b > a ? 1.0 : -1.0});
  }
}

/// Crossings of one edge, band by band, with a running straight-line fit to link the next.
struct Chain {
  std::vector<double> y, x, pol;
  double sy = 0, sx = 0, syy = 0, sxy = 0;
  void add(double yy, const Crossing& c) {
    y.push_back(yy), x.push_back(c.x), pol.push_back(c.polarity);
    sy += yy, sx += c.x, syy += yy * yy, sxy += yy * c.x;
  }
  double predict(double yy) const {
    const double n = static_cast<double>(y.size()), d = n * syy - sy * sy;
    const double b = y.size() >= 3 && d > 0 ? (n * sxy - sy * sx) / d : 0.0;
    return (sx - b * sy) / n + b * yy;
  }
};

/// Least-squares line x = a + b (y - ref) + c polarity through the chain (c: the shift between
/// rising and falling crossings that the bright rim of a film's edge causes; a is midway),
/// refitted once without the crossings more than 3 rms (at least 0.3 px) off it.
EdgeLine fit_line(const Chain& c, double ref) {
  std::vector<bool> use(c.y.size(), true);
  bool both = false;
  for (double p : c.pol) both = both || p != c.pol.front();
  EdgeLine e;
  cv::Vec3d coef;
  for (int pass = 0; pass < 2; ++pass) {
    cv::Matx33d A = cv::Matx33d::zeros();
    cv::Vec3d r = cv::Vec3d::all(0);
    for (std::size_t i = 0; i < c.y.size(); ++i) {
      if (!use[i]) continue;
      const cv::Vec3d f(1, c.y[i] - ref, both ? c.pol[i] : 0);
      A += f * f.t();
      r += f * c.x[i];
    }
    if (!both) A(2, 2) = 1;
    coef = A.solve(r, cv::DECOMP_SVD);
    double ss = 0, n = 0;
    for (std::size_t i = 0; i < c.y.size(); ++i) {
      const double d = c.x[i] - coef[0] - coef[1] * (c.y[i] - ref) - coef[2] * c.pol[i];
      if (use[i]) ss += d * d, n += 1;
    }
    e.pos_px = coef[0], e.slope = coef[1];
    e.rms_px = std::sqrt(ss / n);
    e.bands = static_cast<int>(n);
    const double cut = std::max(0.3, 3 * e.rms_px);
    for (std::size_t i = 0; i < c.y.size(); ++i)
      use[i] = std::abs(c.x[i] - coef[0] - coef[1] * (c.y[i] - ref) - coef[2] * c.pol[i]) <= cut;
  }
  return e;
}

/// Linear interpolation of p (defined at integer columns) at column c, extrapolated at the ends.
double interp(const std::vector<double>& p, double c) {
  const int n = static_cast<int>(p.size());
  const int i = std::clamp(static_cast<int>(std::floor(c)), 0, n - 2);
  return p[i] + (c - i) * (p[i + 1] - p[i]);
}

/// Mean squared residual (capped at 1 px^2) of the fast scan's edges, in fast-scan columns,
/// against the reference edges, with the lag model at tau.
double tau_cost(const std::vector<double>& ref_px, const LineScan& ref,
                const std::vector<double>& fast_px, const LineScan& fast, double tau_ns,
                int* matched = nullptr, double* rms = nullptr) {
  const std::vector<double> pr = lagged_pixel_positions(ref, tau_ns);
  const std::vector<double> pf = lagged_pixel_positions(fast, tau_ns);
  std::vector<double> ref_x;  // the reference edges on the specimen (px)
  for (double c : ref_px) ref_x.push_back(interp(pr, c));
  std::sort(ref_x.begin(), ref_x.end());
  double cost = 0, ss = 0;
  int m = 0;
  for (double c : fast_px) {
    const double x = interp(pf, c);
    auto it = std::lower_bound(ref_x.begin(), ref_x.end(), x);
    double d = 1e300;
    if (it != ref_x.end()) d = *it - x;
    if (it != ref_x.begin() && std::abs(*(it - 1) - x) < std::abs(d)) d = *(it - 1) - x;
    const double slope = std::max(1e-3, std::abs(interp(pf, c + 0.5) - interp(pf, c - 0.5)));
    const double r = d / slope;  // fast-scan columns
    cost += std::min(r * r, 1.0);
    if (std::abs(r) < 1.0) ++m, ss += r * r;
  }
  if (matched) *matched = m;
  if (rms) *rms = m > 0 ? std::sqrt(ss / m) : 0.0;
  return cost / static_cast<double>(fast_px.size());
}

}  // namespace

std::vector<EdgeLine> chessboard_edges_x(const cv::Mat& img, const EdgeSearch& search) {
  if (img.empty() || img.channels() != 1)
    throw std::invalid_argument("chessboard_edges_x: the image must be one channel, not empty");
  if (search.band_rows < 1) throw std::invalid_argument("chessboard_edges_x: band_rows < 1");
  cv::Mat f;
  img.convertTo(f, CV_64F);
  const double lo = percentile(f, 0.10), hi = percentile(f, 0.90);
  const double mid = 0.5 * (lo + hi), step = 0.5 * (hi - lo);
  const int row1 = search.row1 > 0 ? std::min(search.row1, f.rows) : f.rows;
  const int row0 = std::clamp(search.row0, 0, row1);
  const double ref = search.ref_row >= 0 ? search.ref_row : 0.5 * (f.rows - 1);
  const int gap = 4 * search.band_rows;  // rows a line may go unseen (a square's corner)
  std::vector<Chain> chains;
  std::vector<double> profile(static_cast<std::size_t>(f.cols));
  std::vector<Crossing> xs;
  for (int b0 = row0; b0 + search.band_rows <= row1; b0 += search.band_rows) {
    std::fill(profile.begin(), profile.end(), 0.0);
    for (int r = b0; r < b0 + search.band_rows; ++r) {
      const double* row = f.ptr<double>(r);
      for (int c = 0; c < f.cols; ++c) profile[static_cast<std::size_t>(c)] += row[c];
    }
    for (double& v : profile) v /= search.band_rows;
    crossings(profile, mid, step, xs);
    const double yb = b0 + 0.5 * (search.band_rows - 1);
    for (const Crossing& x : xs) {
      Chain* best = nullptr;
      double best_d = search.link_px;
      for (Chain& c : chains) {
        if (yb - c.y.back() > gap || c.y.back() == yb) continue;
        const double d = std::abs(x.x - c.predict(yb));
        if (d < best_d) best_d = d, best = &c;
      }
      if (best) {
        best->add(yb, x);
      } else {
        chains.emplace_back();
        chains.back().add(yb, x);
      }
    }
  }
  // Pieces of one line (a band with two crossings of it starts a second chain) merge.
  auto mean_x = [](const Chain& c) { return c.sx / static_cast<double>(c.x.size()); };
  std::sort(chains.begin(), chains.end(),
            [&](const Chain& a, const Chain& b) { return mean_x(a) < mean_x(b); });
  std::vector<Chain> lines;
  for (const Chain& c : chains) {
    if (!lines.empty() && mean_x(c) - mean_x(lines.back()) < search.link_px) {
      for (std::size_t i = 0; i < c.y.size(); ++i) lines.back().add(c.y[i], {c.x[i], c.pol[i]});
    } else {
      lines.push_back(c);
    }
  }
  std::vector<EdgeLine> edges;
  for (const Chain& c : lines)
    if (static_cast<int>(c.y.size()) >= search.min_bands) edges.push_back(fit_line(c, ref));
  std::sort(edges.begin(), edges.end(),
            [](const EdgeLine& a, const EdgeLine& b) { return a.pos_px < b.pos_px; });
  return edges;
}

std::vector<EdgeLine> chessboard_edges_y(const cv::Mat& img, const EdgeSearch& search) {
  if (img.empty()) throw std::invalid_argument("chessboard_edges_y: the image is empty");
  return chessboard_edges_x(img.t(), search);
}

PitchFit fit_pitch(const std::vector<double>& positions_px) {
  if (positions_px.size() < 3)
    throw std::invalid_argument("fit_pitch: " + std::to_string(positions_px.size()) +
                                " edge positions, at least 3 needed");
  std::vector<double> x = positions_px;
  std::sort(x.begin(), x.end());
  std::vector<double> d;
  for (std::size_t i = 1; i < x.size(); ++i) d.push_back(x[i] - x[i - 1]);
  std::nth_element(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(d.size() / 2), d.end());
  PitchFit fit;
  fit.spacing_px = d[d.size() / 2];
  // The grid's phase: the circular mean of the positions modulo the spacing, which a minority
  // of stray edges cannot pull off the grid.
  double cs = 0, sn = 0;
  for (double xi : x) {
    const double th = 2 * M_PI * (xi - x[0]) / fit.spacing_px;
    cs += std::cos(th), sn += std::sin(th);
  }
  const double anchor = x[0] + fit.spacing_px * std::atan2(sn, cs) / (2 * M_PI);
  fit.offset_px = anchor;
  for (int pass = 0; pass < 3; ++pass) {
    double n = 0, sk = 0, sx = 0, skk = 0, skx = 0;
    for (double xi : x) {
      const double k = std::round((xi - anchor) / fit.spacing_px);
      if (std::abs(xi - fit.offset_px - k * fit.spacing_px) > 0.25 * fit.spacing_px) continue;
      n += 1, sk += k, sx += xi, skk += k * k, skx += k * xi;
    }
    const double det = n * skk - sk * sk;
    if (n < 2 || det <= 0) break;
    fit.spacing_px = (n * skx - sk * sx) / det;
    fit.offset_px = (sx - fit.spacing_px * sk) / n;
  }
  double ss = 0;
  fit.edges = 0;
  for (double xi : x) {
    const double k = std::round((xi - fit.offset_px) / fit.spacing_px);
    const double r = xi - fit.offset_px - k * fit.spacing_px;
    if (std::abs(r) > 0.25 * fit.spacing_px) continue;
    ss += r * r, ++fit.edges;
  }
  fit.rms_px = fit.edges > 0 ? std::sqrt(ss / fit.edges) : 0.0;
  return fit;
}

double pixel_size_um(const std::vector<EdgeLine>& edges, double pitch_um) {
  if (!(pitch_um > 0)) throw std::invalid_argument("pixel_size_um: pitch_um must be > 0");
  std::vector<double> pos;
  double slope = 0;
  for (const EdgeLine& e : edges) pos.push_back(e.pos_px), slope += e.slope;
  const PitchFit fit = fit_pitch(pos);
  slope /= static_cast<double>(edges.size());
  // Along a row the lines of squares tilted by theta lie pitch / cos(theta) apart.
  return pitch_um / (fit.spacing_px / std::sqrt(1 + slope * slope));
}

double calibrated_half_v(double assumed_half_v, int width_px, double pixel_um,
                         double field_width_um) {
  if (!(std::abs(assumed_half_v) > 0) || width_px <= 0 || !(pixel_um > 0) || !(field_width_um > 0))
    throw std::invalid_argument(
        "calibrated_half_v: assumed_half_v must be non-zero, width_px, pixel_um and "
        "field_width_um > 0");
  return assumed_half_v * field_width_um / (width_px * pixel_um);
}

std::vector<double> lagged_pixel_positions(const LineScan& line, double tau_ns) {
  const int n_ao = line.settle + line.width, k = std::max(1, line.ai_per_ao);
  std::vector<double> pos(static_cast<std::size_t>(line.width));
  if (!(tau_ns > 0)) {
    for (int i = 0; i < line.width; ++i) pos[static_cast<std::size_t>(i)] = i;
    return pos;
  }
  const double dt = line.period_ns / k;
  const double a_half = std::exp(-0.5 * dt / tau_ns), a_full = a_half * a_half;
  // One line from the beam at x0 (the run-up's start): the end point is affine in x0, so the
  // periodic steady state of line after line is its fixed point.
  auto run = [&](double x, bool record) {
    for (int s = 0; s < n_ao; ++s) {
      const double v = line.run_up || s >= line.settle ? s - line.settle : 0.0;  // target, px
      double sum = 0;
      for (int m = 0; m < k; ++m) {
        sum += v + (x - v) * a_half;
        x = v + (x - v) * a_full;
      }
      if (record && s >= line.settle) pos[static_cast<std::size_t>(s - line.settle)] = sum / k;
    }
    return x;
  };
  const double b = run(0.0, false), a = run(1.0, false) - b;
  run(a < 1 ? b / (1 - a) : 0.0, true);
  return pos;
}

TauFit fit_coil_tau(const std::vector<double>& reference_px, const LineScan& reference,
                    const std::vector<double>& fast_px, const LineScan& fast, double tau_min_ns,
                    double tau_max_ns) {
  if (reference_px.empty() || fast_px.empty())
    throw std::invalid_argument("fit_coil_tau: no edges (reference " +
                                std::to_string(reference_px.size()) + ", fast " +
                                std::to_string(fast_px.size()) + ")");
  if (!(tau_min_ns > 0) || !(tau_max_ns > tau_min_ns))
    throw std::invalid_argument("fit_coil_tau: need 0 < tau_min_ns < tau_max_ns");
  auto cost = [&](double log_tau) {
    return tau_cost(reference_px, reference, fast_px, fast, std::exp(log_tau));
  };
  constexpr int kGrid = 160;
  const double l0 = std::log(tau_min_ns), l1 = std::log(tau_max_ns), dl = (l1 - l0) / kGrid;
  int best = 0;
  double best_c = 1e300;
  for (int i = 0; i <= kGrid; ++i)
    if (const double c = cost(l0 + i * dl); c < best_c) best_c = c, best = i;
  // Golden-section search between the best grid point's neighbours.
  double a = l0 + std::max(0, best - 1) * dl, b = l0 + std::min(kGrid, best + 1) * dl;
  const double g = 0.5 * (std::sqrt(5.0) - 1);
  double c = b - g * (b - a), d = a + g * (b - a), fc = cost(c), fd = cost(d);
  for (int it = 0; it < 60 && b - a > 1e-6; ++it) {
    if (fc < fd) {
      b = d, d = c, fd = fc, c = b - g * (b - a), fc = cost(c);
    } else {
      a = c, c = d, fc = fd, d = a + g * (b - a), fd = cost(d);
    }
  }
  TauFit fit;
  fit.tau_ns = std::exp(0.5 * (a + b));
  tau_cost(reference_px, reference, fast_px, fast, fit.tau_ns, &fit.edges, &fit.rms_px);
  return fit;
}

int settle_samples_for(double tau_ns, double period_ns, int width_px, double max_error_px) {
  if (!(period_ns > 0) || width_px <= 0 || !(max_error_px > 0))
    throw std::invalid_argument(
        "settle_samples_for: period_ns, width_px and max_error_px must be > 0");
  if (!(tau_ns > 0)) return 0;
  int n = 0;
  while ((width_px - 1 + n) * std::exp(-n * period_ns / tau_ns) > max_error_px) ++n;
  return n;
}

}  // namespace semservo::vision
