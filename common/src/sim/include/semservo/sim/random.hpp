#pragma once
/// Seeded, counter-friendly random numbers for the simulator: same seed, same frames.
#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

namespace semservo::sim {

/// SplitMix64 finaliser: a good 64-bit hash used to derive independent streams from a seed.
constexpr std::uint64_t mix64(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
constexpr std::uint64_t mix64(std::uint64_t a, std::uint64_t b) { return mix64(a ^ mix64(b)); }
constexpr std::uint64_t mix64(std::uint64_t a, std::uint64_t b, std::uint64_t c) {
  return mix64(mix64(a, b), c);
}
/// Uniform in [0, 1) from a hash value.
inline double hash_unit(std::uint64_t h) { return static_cast<double>(h >> 11) * 0x1.0p-53; }

/// xoshiro256** generator seeded through SplitMix64. Not thread-safe: one per stream.
class Rng {
 public:
  explicit Rng(std::uint64_t seed = 1) { reseed(seed); }
  void reseed(std::uint64_t seed) {
    for (auto& w : s_) w = seed = mix64(seed);
  }
  std::uint64_t next() {
    const std::uint64_t result = rotl(s_[1] * 5, 7) * 9;
    const std::uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return result;
  }
  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }
  float uniformf() { return static_cast<float>(next() >> 40) * 0x1.0p-24f; }
  /// Standard normal (Box-Muller, exact).
  double normal() {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    double u1 = uniform(), u2 = uniform();
    if (u1 < 1e-300) u1 = 1e-300;
    const double r = std::sqrt(-2.0 * std::log(u1));
    spare_ = r * std::sin(6.283185307179586 * u2);
    has_spare_ = true;
    return r * std::cos(6.283185307179586 * u2);
  }

 private:
  static std::uint64_t rotl(std::uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  std::array<std::uint64_t, 4> s_{};
  double spare_ = 0;
  bool has_spare_ = false;
};

/// Fast standard-normal sampler for per-pixel noise: inverse CDF table with linear
/// interpolation (4096 cells, tails beyond |z| > 4.5 truncated). Thread safety: immutable.
class FastNormal {
 public:
  static const FastNormal& instance();
  /// One normal deviate from 32 random bits.
  float operator()(std::uint32_t bits) const {
    const std::uint32_t i = bits >> 20;  // 12 bits: cell
    const float f = static_cast<float>(bits & 0xFFFFF) * (1.0f / 1048576.0f);
    return table_[i] + f * (table_[i + 1] - table_[i]);
  }

 private:
  FastNormal();
  std::array<float, 4097> table_{};
};

/// Poisson deviates for means in [0, 12) from tabulated CDFs (bins of 1/32 electron, chosen by
/// stochastic rounding so the mean is exact): the per-pixel shot-noise path. Immutable.
class SmallPoisson {
 public:
  static constexpr double kMaxMean = 12.0;
  static const SmallPoisson& instance();
  /// `r` supplies 64 random bits: 32 pick the bin, 32 the count.
  std::uint32_t operator()(float mean, std::uint64_t r) const {
    const float x = mean * kPerUnit;
    auto b = static_cast<std::uint32_t>(x);
    const float f = x - static_cast<float>(b);
    if (static_cast<float>(r & 0xFFFFFFu) * (1.0f / 16777216.0f) < f) ++b;
    if (b > kBins) b = kBins;
    const std::uint32_t u = static_cast<std::uint32_t>(r >> 32);
    const std::uint32_t* c = &cdf_[b * kK];
    // Branch-free count of CDF entries below u (vectorises); P(k >= 32 | mean < 12) < 1e-7.
    std::uint32_t k = 0;
    for (std::uint32_t i = 0; i < 32; ++i) k += u > c[i] ? 1u : 0u;
    return k;
  }

 private:
  static constexpr int kPerUnit = 32;
  static constexpr std::uint32_t kBins = 12 * kPerUnit;
  static constexpr std::uint32_t kK = 48;
  SmallPoisson();
  std::vector<std::uint32_t> cdf_;
};

/// Poisson deviate: inversion for small means, PTRS (Hörmann 1993) for medium, normal
/// approximation with continuity correction above 64 (skewness < 0.13).
std::uint32_t poisson(Rng& rng, double mean);

}  // namespace semservo::sim
