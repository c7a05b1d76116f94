#include "semservo/scan/scan_plan.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace semservo::scan {
namespace {

using core::Errc;
using core::Error;

constexpr int kMaxRaster = 16384;         // DISS5: up to 16384 x 16384 positions
constexpr double kMaxDwellNs = 1e10;      // 10 s per pixel: beyond it llround and ints overflow
constexpr double kMaxSettleDwells = 1e8;  // settle samples per line, keeps counts in an int
constexpr double kDeg = 3.14159265358979323846 / 180.0;

Error bad(const std::string& why) { return Error(Errc::invalid_argument, "scan: " + why); }
Error outside(const std::string& why) { return Error(Errc::out_of_range, "scan: " + why); }

/// Pixels (x) or lines (y) of one axis of the scan area, or the error naming the value.
core::Result<int> area_axis(char a, int raster, int offset, int rep, int step) {
  const char* size = a == 'x' ? "width" : "height";
  if (raster < 1 || raster > kMaxRaster)
    return bad(fmt::format("raster {} {} is outside 1..{}", size, raster, kMaxRaster));
  if (step < 1) return bad(fmt::format("{}_step {} must be at least 1 raster position", a, step));
  if (rep < 0) return bad(fmt::format("{}_rep {} must be >= 0 (0: to the raster edge)", a, rep));
  if (offset < 0 || offset >= raster)
    return outside(fmt::format("{}_offset {} is outside the raster {} {} (0..{})", a, offset, size,
                               raster, raster - 1));
  const int n = rep == 0 ? (raster - offset) / step : rep;
  const long long end = offset + static_cast<long long>(std::max(n, 1)) * step;
  if (end > raster)
    return outside(fmt::format(
        "scan area {}: {}_offset {} + {} pixels x {}_step {} = {} raster positions, beyond the "
        "raster {} {}: lower the offset, the step or {}_rep",
        a, a, offset, std::max(n, 1), a, step, end, size, raster, a));
  return n;
}

core::Status check_finite(const char* name, double v) {
  if (!std::isfinite(v)) return bad(fmt::format("{} is not a finite number ({})", name, v));
  return {};
}

/// Settle samples: ceil(settle / period - 0.01) repeats (the -0.01 as Odemis: a settle of
/// exactly n periods does not dose the first pixel an extra time).
core::Result<int> settle_count(const char* name, double settle_ns, double period_ns) {
  if (!std::isfinite(settle_ns) || settle_ns < 0)
    return bad(fmt::format("{} {} must be a finite number >= 0", name, settle_ns));
  const double n = std::ceil(settle_ns / period_ns - 0.01);
  if (n > kMaxSettleDwells)
    return bad(fmt::format("{} {} ns is more than {:g} dwells of {} ns", name, settle_ns,
                           kMaxSettleDwells, period_ns));
  return static_cast<int>(std::max(n, 0.0));
}

/// The AO period: dwell rounded to oversampling x quantum, refused below what the DAQ can do.
core::Result<double> ao_period(const ScanSettings& s, const DaqTiming& d) {
  if (!std::isfinite(d.period_quantum_ns) || d.period_quantum_ns <= 0)
    return bad(fmt::format("DAQ period quantum {} ns must be > 0", d.period_quantum_ns));
  if (!std::isfinite(d.min_ao_period_ns) || d.min_ao_period_ns < 0 ||
      !std::isfinite(d.min_ai_period_ns) || d.min_ai_period_ns < 0)
    return bad(fmt::format("DAQ minimum periods (AO {} ns, AI {} ns) must be finite and >= 0",
                           d.min_ao_period_ns, d.min_ai_period_ns));
  if (d.max_block_samples < 1) return bad("DAQ max_block_samples must be at least 1");
  if (s.oversampling < 1)
    return bad(fmt::format("oversampling {} must be at least 1 detector sample per pixel",
                           s.oversampling));
  if (!std::isfinite(s.dwell_ns) || s.dwell_ns <= 0 || s.dwell_ns > kMaxDwellNs)
    return bad(fmt::format("dwell {} ns is outside (0, {:g}] ns", s.dwell_ns, kMaxDwellNs));
  const double q = d.period_quantum_ns, osr = s.oversampling;
  const double k = std::max(1.0, std::round(s.dwell_ns / (osr * q)));  // quanta per AI sample
  // The fewest quanta per AI sample that both the AI and the AO (osr x AI period) accept.
  const double k_min = std::max({1.0, std::ceil(d.min_ai_period_ns / q - 1e-9),
                                 std::ceil(d.min_ao_period_ns / (osr * q) - 1e-9)});
  if (k < k_min)
    return bad(fmt::format(
        "dwell {} ns (rounded to {} ns) is too short for the DAQ: a pixel needs one AO sample "
        ">= {} ns and {} AI samples (oversampling) of >= {} ns each, in steps of {} ns; the "
        "shortest possible dwell is {} ns (or lower the oversampling)",
        s.dwell_ns, k * q * osr, d.min_ao_period_ns, s.oversampling, d.min_ai_period_ns, q,
        k_min * q * osr));
  return k * q * osr;
}

core::Status check_settings(const ScanSettings& s, const FieldVolts& f,
                            const std::array<SafeRange, 2>& safe) {
  if (s.line_repeat < 1) return bad(fmt::format("line_repeat {} must be >= 1", s.line_repeat));
  if (s.frame_repeat < 1) return bad(fmt::format("frame_repeat {} must be >= 1", s.frame_repeat));
  if (s.bit_depth != 8 && s.bit_depth != 16)
    return bad(fmt::format("bit_depth {} must be 8 or 16", s.bit_depth));
  for (auto [name, v] : {std::pair{"rotation_deg", s.rotation_deg},
                         {"shift x", s.shift[0]},
                         {"shift y", s.shift[1]},
                         {"offset", s.offset},
                         {"gain", s.gain},
                         {"field centre_x_v", f.centre_x_v},
                         {"field centre_y_v", f.centre_y_v},
                         {"field half_x_v", f.half_x_v},
                         {"field half_y_v", f.half_y_v}})
    if (auto st = check_finite(name, v)) return st;
  if (f.half_x_v == 0 || f.half_y_v == 0)
    return bad(fmt::format("field half volts ({}, {}) must not be 0: the field would not move",
                           f.half_x_v, f.half_y_v));
  for (int a = 0; a < 2; ++a) {
    const SafeRange& r = safe[a];
    if (!std::isfinite(r.min_v) || !std::isfinite(r.max_v) || !(r.min_v < r.max_v))
      return bad(fmt::format("safe range of {} [{}, {}] V must be finite with min < max",
                             a == 0 ? "x" : "y", r.min_v, r.max_v));
  }
  return {};
}

}  // namespace

core::Result<ScanPlan> ScanPlan::make(const ScanSettings& s, const FieldVolts& field,
                                      const std::array<SafeRange, 2>& safe, const DaqTiming& daq) {
  const ScanArea& a = s.area;
  auto nx = area_axis('x', a.width, a.x_offset, a.x_rep, a.x_step);
  if (!nx) return nx.error();
  auto ny = area_axis('y', a.height, a.y_offset, a.y_rep, a.y_step);
  if (!ny) return ny.error();
  if (auto st = check_settings(s, field, safe)) return st;
  auto period = ao_period(s, daq);
  if (!period) return period.error();
  auto settle = settle_count("settle_ns", s.settle_ns, *period);
  if (!settle) return settle.error();
  auto frame_settle = settle_count("frame_settle_ns", s.frame_settle_ns, *period);
  if (!frame_settle) return frame_settle.error();

  ScanPlan p;
  p.s_ = s, p.field_ = field;
  p.out_w_ = *nx, p.out_h_ = *ny;
  p.ao_period_ns_ = *period;
  p.settle_n_ = *settle, p.frame_settle_n_ = *frame_settle;

  // Blocks: as many whole lines (every pass) as fit the DAQ's block with the frame settle.
  const std::size_t pass = static_cast<std::size_t>(s.line_repeat) * p.line_samples();
  const std::size_t fs = static_cast<std::size_t>(p.frame_settle_n_);
  if (fs + pass > daq.max_block_samples)
    return bad(fmt::format(
        "one line ({} line repeats x ({} settle + {} pixels) AO samples, plus {} frame settle) "
        "exceeds the DAQ's block of {} samples: lower line_repeat, the width or the settle",
        s.line_repeat, p.settle_n_, p.out_w_, fs, daq.max_block_samples));
  p.lines_per_block_ = static_cast<int>(std::min<std::size_t>(static_cast<std::size_t>(p.out_h_),
                                                              (daq.max_block_samples - fs) / pass));

  // Raster position of pixel (col, line): offset + (i + 0.5) step, i.e. the pixel's centre;
  // rotated about the field centre in raster units (square raster positions), then shifted.
  const double c = std::cos(s.rotation_deg * kDeg), sn = std::sin(s.rotation_deg * kDeg);
  const double W = a.width, H = a.height;
  const double rx0 = a.x_offset + 0.5 * a.x_step - 0.5 * W;
  const double ry0 = a.y_offset + 0.5 * a.y_step - 0.5 * H;
  const double hx = 2.0 * field.half_x_v / W, hy = 2.0 * field.half_y_v / H;
  p.v00_ = {field.centre_x_v + field.half_x_v * s.shift[0] + hx * (c * rx0 - sn * ry0),
            field.centre_y_v + field.half_y_v * s.shift[1] + hy * (sn * rx0 + c * ry0)};
  p.d_col_ = {static_cast<float>(hx * c * a.x_step), static_cast<float>(hy * sn * a.x_step)};
  p.d_line_ = {-hx * sn * a.y_step, hy * c * a.y_step};

  const std::array<SafeRange, 2> ext = p.extent_v();
  for (int ax = 0; ax < 2; ++ax) {
    const bool low = ext[ax].min_v<safe[ax].min_v, high = ext[ax].max_v> safe[ax].max_v;
    if (!low && !high) continue;
    const char* n = ax == 0 ? "x" : "y";
    return outside(fmt::format(
        "the {} deflection would reach {:.6g} V, outside the scan input's safe range [{:g}, {:g}] "
        "V; nothing was played: lower the field volts (centre_{}_v {:g} V, half_{}_v {:g} V at "
        "this magnification), the beam shift ({:g}, {:g}), the rotation ({:g} deg){} or the "
        "scan area",
        n, low ? ext[ax].min_v : ext[ax].max_v, safe[ax].min_v, safe[ax].max_v, n,
        ax == 0 ? field.centre_x_v : field.centre_y_v, n, ax == 0 ? field.half_x_v : field.half_y_v,
        s.shift[0], s.shift[1], s.rotation_deg,
        s.settle_run_up ? fmt::format(", the settle run-up ({} pixels)", p.settle_n_) : ""));
  }
  return p;
}

std::size_t ScanPlan::line_samples() const {
  return static_cast<std::size_t>(settle_n_) + static_cast<std::size_t>(out_w_);
}

int ScanPlan::blocks() const { return (out_h_ + lines_per_block_ - 1) / lines_per_block_; }

int ScanPlan::block_lines(int block) const {
  if (block < 0 || block >= blocks())
    throw std::out_of_range(fmt::format("scan: block {} outside 0..{}", block, blocks() - 1));
  return std::min(lines_per_block_, out_h_ - block_first_line(block));
}

std::size_t ScanPlan::block_ao_samples(int block) const {
  const std::size_t lines = static_cast<std::size_t>(block_lines(block));
  return lines * static_cast<std::size_t>(s_.line_repeat) * line_samples() +
         (block == 0 ? static_cast<std::size_t>(frame_settle_n_) : 0);
}

std::size_t ScanPlan::frame_ao_samples() const {
  return static_cast<std::size_t>(frame_settle_n_) + static_cast<std::size_t>(out_h_) *
                                                         static_cast<std::size_t>(s_.line_repeat) *
                                                         line_samples();
}

std::size_t ScanPlan::total_ao_samples() const {
  return frame_ao_samples() * static_cast<std::size_t>(s_.frame_repeat);
}

double ScanPlan::frame_time_ns() const {
  return static_cast<double>(total_ao_samples()) * ao_period_ns_;
}

std::array<float, 2> ScanPlan::line_base_v(int line) const {
  return {static_cast<float>(v00_[0] + line * d_line_[0]),
          static_cast<float>(v00_[1] + line * d_line_[1])};
}

std::array<float, 2> ScanPlan::pixel_v(int col, int line) const {
  const std::array<float, 2> b = line_base_v(line);
  const float fc = static_cast<float>(col);
  return {b[0] + fc * d_col_[0], b[1] + fc * d_col_[1]};
}

int ScanPlan::first_col(int line, int repeat) const {
  const int run_up = s_.settle_run_up ? settle_n_ : 0;
  return reversed(line, repeat) ? out_w_ - 1 + run_up : -run_up;
}

std::array<float, 2> ScanPlan::park_v() const { return pixel_v(first_col(0, 0), 0); }

std::array<SafeRange, 2> ScanPlan::extent_v() const {
  std::array<SafeRange, 2> e{SafeRange{1e300, -1e300}, SafeRange{1e300, -1e300}};
  // The corners of the columns c0..c1 over the lines l0..l1 (each sample is monotone in both).
  const auto corners = [&](int c0, int c1, int l0, int l1) {
    for (int line : {l0, l1})
      for (int col : {c0, c1}) {
        const std::array<float, 2> v = pixel_v(col, line);
        for (int a = 0; a < 2; ++a)
          e[a].min_v = std::min<double>(e[a].min_v, v[a]),
          e[a].max_v = std::max<double>(e[a].max_v, v[a]);
      }
  };
  // Forward passes reach first_col(.) = -run-up on the left, reversed ones out_w - 1 + run-up
  // on the right; with serpentine and one pass per line they are the even and the odd lines.
  const int run_up = s_.settle_run_up ? settle_n_ : 0, last = out_h_ - 1, n = out_w_;
  if (!s_.serpentine) {
    corners(-run_up, n - 1, 0, last);
  } else if (s_.line_repeat > 1) {
    corners(-run_up, n - 1, 0, last);
    corners(0, n - 1 + run_up, 0, last);
  } else {
    corners(-run_up, n - 1, 0, last - last % 2);
    if (last > 0) corners(0, n - 1 + run_up, 1, last % 2 ? last : last - 1);
  }
  return e;
}

std::array<double, 2> ScanPlan::volts_to_field(float x_v, float y_v) const {
  return {(x_v - field_.centre_x_v) / field_.half_x_v, (y_v - field_.centre_y_v) / field_.half_y_v};
}

namespace {
float* repeat_point(float* o, std::array<float, 2> v, int n) {
  for (int i = 0; i < n; ++i) o[2 * i] = v[0], o[2 * i + 1] = v[1];
  return o + 2 * n;
}

/// Samples of columns c0, c0 + dir, ... (count of them) on the line whose column 0 is at `b`:
/// the arithmetic of pixel_v (base + col x step, no fused multiply-add: the library builds with
/// -ffp-contract=off), so the samples are the ones extent_v() bounds.
template <int kDir>
float* ramp(float* o, std::array<float, 2> b, std::array<float, 2> d, int c0, int count) {
  const float bx = b[0], by = b[1], dx = d[0], dy = d[1];
  for (int k = 0; k < count; ++k) {
    const float fc = static_cast<float>(c0 + kDir * k);
    o[2 * k] = bx + fc * dx, o[2 * k + 1] = by + fc * dy;
  }
  return o + 2 * static_cast<std::size_t>(count);
}
}  // namespace

void ScanPlan::waveform(int block, std::span<float> xy_v) const {
  const std::size_t need = 2 * block_ao_samples(block);
  if (xy_v.size() != need)
    throw std::invalid_argument(fmt::format("scan: waveform of block {} needs {} floats, not {}",
                                            block, need, xy_v.size()));
  float* o = xy_v.data();
  if (block == 0) o = repeat_point(o, park_v(), frame_settle_n_);
  const int l0 = block_first_line(block), l1 = l0 + block_lines(block), n = out_w_;
  const bool run_up = s_.settle_run_up;
  for (int line = l0; line < l1; ++line) {
    const std::array<float, 2> b = line_base_v(line);
    for (int r = 0; r < s_.line_repeat; ++r) {
      const bool rev = reversed(line, r);
      const int c0 = first_col(line, r);
      if (!run_up) o = repeat_point(o, pixel_v(c0, line), settle_n_);
      const int count = n + (run_up ? settle_n_ : 0);
      o = rev ? ramp<-1>(o, b, d_col_, c0, count) : ramp<1>(o, b, d_col_, c0, count);
    }
  }
}

}  // namespace semservo::scan
