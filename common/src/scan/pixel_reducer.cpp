#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "semservo/scan/scan_plan.hpp"

namespace semservo::scan {
namespace {

/// acc[j] (or acc[n-1-j] when reversed) += the sum of the K samples of pixel j. K a constant
/// for the common oversamplings, so the inner sum unrolls and the loop vectorises.
template <int K, bool kReversed>
void add_line_k(const float* in, float* acc, int n) {
  for (int j = 0; j < n; ++j) {
    float s = 0;
    for (int k = 0; k < K; ++k) s += in[j * K + k];
    acc[kReversed ? n - 1 - j : j] += s;
  }
}

template <bool kReversed>
void add_line_any(const float* in, float* acc, int n, int osr) {
  for (int j = 0; j < n; ++j) {
    const float* p = in + static_cast<std::size_t>(j) * osr;
    float s = 0;
    for (int k = 0; k < osr; ++k) s += p[k];
    acc[kReversed ? n - 1 - j : j] += s;
  }
}

template <bool kReversed>
void add_line(const float* in, float* acc, int n, int osr) {
  switch (osr) {
    case 1:
      return add_line_k<1, kReversed>(in, acc, n);
    case 2:
      return add_line_k<2, kReversed>(in, acc, n);
    case 4:
      return add_line_k<4, kReversed>(in, acc, n);
    case 8:
      return add_line_k<8, kReversed>(in, acc, n);
    default:
      return add_line_any<kReversed>(in, acc, n, osr);
  }
}

}  // namespace

PixelReducer::PixelReducer(const ScanPlan& plan, double ai_min_v, double ai_max_v)
    : plan_(&plan), ai_min_v_(ai_min_v), ai_max_v_(ai_max_v) {
  if (!std::isfinite(ai_min_v) || !std::isfinite(ai_max_v) || !(ai_min_v < ai_max_v))
    throw std::invalid_argument(fmt::format(
        "scan: detector range [{}, {}] V must be finite with min < max", ai_min_v, ai_max_v));
  begin_frame();
}

void PixelReducer::begin_frame() {
  acc_ = cv::Mat::zeros(plan_->out_height(), plan_->out_width(), CV_32F);
  passes_.assign(static_cast<std::size_t>(plan_->blocks()), 0);
  lines_done_ = 0;
}

void PixelReducer::accumulate(int pass, int block, std::span<const float> ai_v) {
  const ScanPlan& p = *plan_;
  const ScanSettings& s = p.settings();
  if (block < 0 || block >= p.blocks())
    throw std::invalid_argument(
        fmt::format("scan reducer: block {} outside 0..{}", block, p.blocks() - 1));
  int& done = passes_[static_cast<std::size_t>(block)];
  if (pass != done || pass >= s.frame_repeat)
    throw std::invalid_argument(
        fmt::format("scan reducer: block {} expects frame pass {} of {}, got pass {}", block,
                    std::min(done, s.frame_repeat - 1), s.frame_repeat, pass));
  const std::size_t osr = static_cast<std::size_t>(p.ai_per_ao());
  const std::size_t need = p.block_ao_samples(block) * osr;
  if (ai_v.size() != need)
    throw std::invalid_argument(fmt::format(
        "scan reducer: block {} needs {} detector samples, got {}", block, need, ai_v.size()));

  const int n = p.out_width(), l0 = p.block_first_line(block);
  const float* in = ai_v.data();
  if (block == 0) in += static_cast<std::size_t>(p.frame_settle_samples()) * osr;
  const std::size_t settle = static_cast<std::size_t>(p.settle_samples()) * osr;
  const std::size_t line = static_cast<std::size_t>(n) * osr;
  for (int l = l0; l < l0 + p.block_lines(block); ++l) {
    float* acc = acc_.ptr<float>(l);
    for (int r = 0; r < s.line_repeat; ++r) {
      in += settle;
      if (p.reversed(l, r))
        add_line<true>(in, acc, n, static_cast<int>(osr));
      else
        add_line<false>(in, acc, n, static_cast<int>(osr));
      in += line;
    }
  }
  ++done;
  while (lines_done_ < p.out_height() &&
         passes_[static_cast<std::size_t>(lines_done_ / p.lines_per_block())] == s.frame_repeat)
    lines_done_ = std::min(p.out_height(), lines_done_ + p.lines_per_block());
}

cv::Mat PixelReducer::finish() const {
  const ScanPlan& p = *plan_;
  const ScanSettings& s = p.settings();
  const bool deep = s.bit_depth == 16;
  cv::Mat out(p.out_height(), p.out_width(), deep ? CV_16UC1 : CV_8UC1, cv::Scalar(0));
  const float full = deep ? 65535.f : 255.f;
  // grey = clamp(((mean - ai_min) / range - 0.5) gain + 0.5 + offset) x full = clamp(a sum + b)
  const double range = ai_max_v_ - ai_min_v_;
  const double b = (-ai_min_v_ / range - 0.5) * s.gain + 0.5 + s.offset;
  const int n = p.out_width();
  for (int l = 0; l < p.out_height(); ++l) {
    const int passes = passes_[static_cast<std::size_t>(l / p.lines_per_block())];
    if (passes == 0) continue;
    const double count = static_cast<double>(passes) * s.line_repeat * p.ai_per_ao();
    const float a = static_cast<float>(s.gain / (range * count)), bf = static_cast<float>(b);
    const float* acc = acc_.ptr<float>(l);
    auto convert = [&](auto* row) {
      for (int j = 0; j < n; ++j) {
        const float t = std::clamp(acc[j] * a + bf, 0.f, 1.f) * full + 0.5f;
        row[j] = static_cast<std::remove_pointer_t<decltype(row)>>(t);
      }
    };
    if (deep)
      convert(out.ptr<std::uint16_t>(l));
    else
      convert(out.ptr<std::uint8_t>(l));
  }
  return out;
}

}  // namespace semservo::scan
