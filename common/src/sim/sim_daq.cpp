#include "semservo/sim/sim_daq.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <thread>

#include "semservo/sim/random.hpp"

namespace semservo::sim {
namespace {

using core::Errc;
using Clock = std::chrono::steady_clock;

/// AO samples turned into AI values per World::sample_beam call: large enough that the render
/// raster's margins cost little, small enough to stay a few tens of ms ahead of the reader.
constexpr std::size_t kChunkAiValues = std::size_t{1} << 16;

bool within(const hw::AnalogRangeV& inner, const hw::AnalogRangeV& outer) {
  return inner.min_v < inner.max_v && inner.min_v >= outer.min_v && inner.max_v <= outer.max_v;
}

/// The first AO value outside `r` (interleaved volts), or nullptr.
const float* first_outside(std::span<const float> v, const hw::AnalogRangeV& r) {
  for (const float& x : v)
    if (!(x >= r.min_v && x <= r.max_v)) return &x;
  return nullptr;
}

/// Field-fraction length of the waveform's typical step between AO samples (the pixel pitch):
/// the median of the non-zero steps; 0 when fewer than 16 steps move the beam.
double median_step(std::span<const float> xy, double half_x_v, double half_y_v) {
  std::vector<double> steps;
  for (std::size_t i = 2; i + 1 < xy.size(); i += 2) {
    const double d = std::hypot((xy[i] - xy[i - 2]) / half_x_v, (xy[i + 1] - xy[i - 1]) / half_y_v);
    if (d > 1e-7) steps.push_back(d);
  }
  if (steps.size() < 16) return 0;
  auto mid = steps.begin() + static_cast<std::ptrdiff_t>(steps.size() / 2);
  std::nth_element(steps.begin(), mid, steps.end());
  return *mid;
}

}  // namespace

core::Status SimDaqConfig::validate() const {
  auto bad = [](const char* field, double v, const char* allowed) {
    return core::Status(Errc::invalid_argument,
                        fmt::format("sim DAQ: {} = {} is not {}", field, v, allowed));
  };
  if (!(coil_tau_ns >= 0) || !std::isfinite(coil_tau_ns))
    return bad("coil_tau_ns", coil_tau_ns, ">= 0");
  if (!(std::abs(half_x_v) > 0)) return bad("half_x_v", half_x_v, "non-zero");
  if (!(std::abs(half_y_v) > 0)) return bad("half_y_v", half_y_v, "non-zero");
  if (!(detector_bandwidth_hz >= 0))
    return bad("detector_bandwidth_hz", detector_bandwidth_hz, ">= 0");
  if (!(video_white_v != video_black_v))
    return bad("video_white_v", video_white_v, "!= video_black_v");
  if (!(ao_range.min_v < ao_range.max_v))
    return bad("ao_range.max_v", ao_range.max_v, "> ao_range.min_v");
  if (!(ai_range.min_v < ai_range.max_v))
    return bad("ai_range.max_v", ai_range.max_v, "> ai_range.min_v");
  if (!(period_quantum_ns > 0)) return bad("period_quantum_ns", period_quantum_ns, "> 0");
  if (!(min_ao_period_ns > 0)) return bad("min_ao_period_ns", min_ao_period_ns, "> 0");
  if (!(min_ai_period_ns > 0)) return bad("min_ai_period_ns", min_ai_period_ns, "> 0");
  if (buffer_samples < 2) return bad("buffer_samples", static_cast<double>(buffer_samples), ">= 2");
  if (adc_bits < 8 || adc_bits > 24) return bad("adc_bits", adc_bits, "in 8..24");
  return {};
}

SimDaq::SimDaq(std::shared_ptr<World> world, SimDaqConfig cfg)
    : world_(std::move(world)), cfg_(std::move(cfg)) {
  target_x_v_ = beam_x_v_ = cfg_.centre_x_v;
  target_y_v_ = beam_y_v_ = cfg_.centre_y_v;
}

SimDaq::~SimDaq() { stop(); }

core::Status SimDaq::open() {
  if (!world_) return {Errc::failed_precondition, "sim DAQ: no simulated World to scan"};
  if (auto st = cfg_.validate()) return st;
  std::lock_guard lk(mu_);
  open_ = true;
  beam_t_ns_ = world_->now_ns();
  return {};
}

void SimDaq::close() {
  stop();
  std::lock_guard lk(mu_);
  open_ = prepared_ = false;
}

bool SimDaq::is_open() const {
  std::lock_guard lk(mu_);
  return open_;
}

hw::DaqCapabilities SimDaq::capabilities() const {
  hw::DaqCapabilities c;
  c.device = "sim";
  c.ao_channels = 2;
  c.ai_channels = 1;
  c.ao_ranges = {cfg_.ao_range};
  c.ai_ranges = {cfg_.ai_range};
  c.min_ao_period_ns = cfg_.min_ao_period_ns;
  c.min_ai_period_ns = cfg_.min_ai_period_ns;
  c.period_quantum_ns = cfg_.period_quantum_ns;
  c.buffer_samples = cfg_.buffer_samples;
  return c;
}

core::Result<hw::DaqStreamConfig> SimDaq::prepare(const hw::DaqStreamConfig& want) {
  std::lock_guard lk(mu_);
  if (!open_) return core::Error(Errc::failed_precondition, "sim DAQ: prepare before open()");
  if (running_) return core::Error(Errc::busy, "sim DAQ: prepare while a stream runs");
  if (want.ao_channels != std::vector<int>{0, 1})
    return core::Error(Errc::invalid_argument,
                       fmt::format("sim DAQ: AO channels must be [0, 1] (x, y deflection), not {}",
                                   fmt::join(want.ao_channels, ", ")));
  if (want.ai_channels != std::vector<int>{0})
    return core::Error(Errc::invalid_argument,
                       fmt::format("sim DAQ: AI channels must be [0] (the SE detector; the "
                                   "simulator has one), not {}",
                                   fmt::join(want.ai_channels, ", ")));
  if (!within(want.ao_range, cfg_.ao_range))
    return core::Error(Errc::out_of_range,
                       fmt::format("sim DAQ: AO range {}..{} V is not inside the board's {}..{} V",
                                   want.ao_range.min_v, want.ao_range.max_v, cfg_.ao_range.min_v,
                                   cfg_.ao_range.max_v));
  if (!within(want.ai_range, cfg_.ai_range))
    return core::Error(Errc::out_of_range,
                       fmt::format("sim DAQ: AI range {}..{} V is not inside the board's {}..{} V",
                                   want.ai_range.min_v, want.ai_range.max_v, cfg_.ai_range.min_v,
                                   cfg_.ai_range.max_v));
  if (want.ai_per_ao < 1)
    return core::Error(Errc::invalid_argument,
                       fmt::format("sim DAQ: ai_per_ao {} is not >= 1", want.ai_per_ao));
  if (!(want.ao_period_ns > 0) || !std::isfinite(want.ao_period_ns))
    return core::Error(Errc::invalid_argument,
                       fmt::format("sim DAQ: AO period {} ns is not > 0", want.ao_period_ns));
  // Both timers tick at the quantum: the AI period is a whole number of ticks and the AO period
  // ai_per_ao of them.
  const double q = cfg_.period_quantum_ns, k = want.ai_per_ao;
  const double ai_ns = std::max(1.0, std::round(want.ao_period_ns / k / q)) * q;
  const double ao_ns = ai_ns * k;
  if (ao_ns < cfg_.min_ao_period_ns)
    return core::Error(Errc::out_of_range,
                       fmt::format("sim DAQ: AO period {} ns is shorter than the board's minimum "
                                   "{} ns",
                                   ao_ns, cfg_.min_ao_period_ns));
  if (ai_ns < cfg_.min_ai_period_ns)
    return core::Error(
        Errc::out_of_range,
        fmt::format("sim DAQ: AI period {} ns (AO period {} ns / ai_per_ao {}) is shorter than "
                    "the board's minimum {} ns: the shortest AO period at ai_per_ao {} is {} ns",
                    ai_ns, ao_ns, want.ai_per_ao, cfg_.min_ai_period_ns, want.ai_per_ao,
                    std::ceil(cfg_.min_ai_period_ns / q) * q * k));
  stream_ = want;
  stream_.ao_range = cfg_.ao_range;
  stream_.ai_range = cfg_.ai_range;
  stream_.ao_period_ns = ao_ns;
  prepared_ = true;
  return stream_;
}

core::Status SimDaq::start(std::span<const float> preload_ao_v) {
  std::lock_guard lk(mu_);
  if (!prepared_) return {Errc::failed_precondition, "sim DAQ: start before prepare()"};
  if (running_) return {Errc::busy, "sim DAQ: start while a stream runs"};
  if (preload_ao_v.size() % 2 != 0)
    return {Errc::invalid_argument,
            fmt::format("sim DAQ: preload of {} values is not whole x, y samples",
                        preload_ao_v.size())};
  if (preload_ao_v.size() > cfg_.buffer_samples)
    return {Errc::out_of_range,
            fmt::format("sim DAQ: preload of {} values exceeds the AO buffer of {} samples",
                        preload_ao_v.size(), cfg_.buffer_samples)};
  if (const float* x = first_outside(preload_ao_v, stream_.ao_range))
    return {Errc::out_of_range, fmt::format("sim DAQ: AO value {} V is outside the range {}..{} V",
                                            *x, stream_.ao_range.min_v, stream_.ao_range.max_v)};
  // The coils settle on the parked point until the stream starts.
  t_start_ns_ = world_->now_ns();
  const double tau = cfg_.coil_tau_ns;
  const double a = tau > 0 ? std::exp(-static_cast<double>(t_start_ns_ - beam_t_ns_) / tau) : 0;
  beam_x_v_ = target_x_v_ + (beam_x_v_ - target_x_v_) * a;
  beam_y_v_ = target_y_v_ + (beam_y_v_ - target_y_v_) * a;
  beam_t_ns_ = t_start_ns_;
  ao_queue_.assign(preload_ao_v.begin(), preload_ao_v.end());
  ai_ready_.clear(), clean_ready_.clear(), clean_taken_.clear();
  ao_played_ = ai_read_ = 0;
  raster_width_ = 0;
  lp_init_ = false;
  running_ = true, stopped_ = false;
  return {};
}

core::Status SimDaq::write_ao(std::span<const float> ao_v, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  std::unique_lock lk(mu_);
  if (!running_) return {Errc::failed_precondition, "sim DAQ: write_ao without a running stream"};
  if (ao_v.size() % 2 != 0)
    return {Errc::invalid_argument,
            fmt::format("sim DAQ: write_ao of {} values is not whole x, y samples", ao_v.size())};
  if (const float* x = first_outside(ao_v, stream_.ao_range))
    return {Errc::out_of_range, fmt::format("sim DAQ: AO value {} V is outside the range {}..{} V",
                                            *x, stream_.ao_range.min_v, stream_.ao_range.max_v)};
  if (stream_.ao_samples > 0 &&
      ao_played_ + (ao_queue_.size() + ao_v.size()) / 2 > stream_.ao_samples)
    return {
        Errc::out_of_range,
        fmt::format("sim DAQ: write_ao past the stream's end ({} AO samples)", stream_.ao_samples)};
  std::size_t done = 0;
  while (done < ao_v.size()) {
    const std::size_t space = cfg_.buffer_samples - std::min(cfg_.buffer_samples, ao_queue_.size());
    const std::size_t n = std::min(space - space % 2, ao_v.size() - done);
    ao_queue_.insert(ao_queue_.end(), ao_v.begin() + static_cast<std::ptrdiff_t>(done),
                     ao_v.begin() + static_cast<std::ptrdiff_t>(done + n));
    done += n;
    if (n > 0) cv_.notify_all();
    if (done == ao_v.size()) break;
    if (!cv_.wait_until(lk, deadline,
                        [&] { return stopped_ || ao_queue_.size() + 2 <= cfg_.buffer_samples; }))
      return {Errc::timeout,
              fmt::format("sim DAQ: AO buffer of {} samples still full after {} ms (nothing "
                          "reads AI); {} of {} values written",
                          cfg_.buffer_samples, timeout.count(), done, ao_v.size())};
    if (stopped_) return {Errc::cancelled, "sim DAQ: stream stopped during write_ao"};
  }
  return {};
}

core::Status SimDaq::read_ai(std::span<float> out, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  std::unique_lock lk(mu_);
  if (stopped_) return {Errc::cancelled, "sim DAQ: stream stopped"};
  if (!running_) return {Errc::failed_precondition, "sim DAQ: read_ai without a running stream"};
  const auto k = static_cast<std::uint64_t>(stream_.ai_per_ao);
  while (ai_ready_.size() < out.size()) {
    if (ao_queue_.size() >= 2) {
      if (auto st = generate(lk)) return st;
      if (stopped_) return {Errc::cancelled, "sim DAQ: stream stopped"};
      continue;
    }
    if (stream_.ao_samples > 0 && ao_played_ >= stream_.ao_samples)
      return {Errc::out_of_range,
              fmt::format("sim DAQ: read_ai of {} values past the stream's end ({} AI values "
                          "left)",
                          out.size(), ai_ready_.size())};
    if (!cv_.wait_until(lk, deadline, [&] { return stopped_ || ao_queue_.size() >= 2; }))
      return {Errc::timeout,
              fmt::format("sim DAQ: only {} of {} AI values within {} ms: the AO queue ran dry "
                          "(write_ao is not keeping up)",
                          ai_ready_.size(), out.size(), timeout.count())};
    if (stopped_) return {Errc::cancelled, "sim DAQ: stream stopped"};
  }
  // The values exist once their samples are taken: the World's clock reaches their end.
  const double ai_ns = stream_.ao_period_ns / static_cast<double>(k);
  const auto t_end =
      t_start_ns_ +
      static_cast<std::int64_t>(std::llround(static_cast<double>(ai_read_ + out.size()) * ai_ns));
  if (world_->real_time()) {
    while (world_->now_ns() < t_end) {
      if (Clock::now() >= deadline)
        return {Errc::timeout,
                fmt::format("sim DAQ: AI values not sampled within {} ms", timeout.count())};
      cv_.wait_for(lk, std::chrono::microseconds(200));
      if (stopped_) return {Errc::cancelled, "sim DAQ: stream stopped"};
    }
  } else if (const std::int64_t now = world_->now_ns(); now < t_end) {
    world_->advance_time_s(static_cast<double>(t_end - now) * 1e-9);
  }
  std::copy_n(ai_ready_.begin(), out.size(), out.begin());
  ai_ready_.erase(ai_ready_.begin(), ai_ready_.begin() + static_cast<std::ptrdiff_t>(out.size()));
  if (cfg_.keep_clean) {
    const auto n = static_cast<std::ptrdiff_t>(out.size());
    clean_taken_.insert(clean_taken_.end(), clean_ready_.begin(), clean_ready_.begin() + n);
    clean_ready_.erase(clean_ready_.begin(), clean_ready_.begin() + n);
  }
  ai_read_ += out.size();
  return {};
}

core::Status SimDaq::generate(std::unique_lock<std::mutex>& lk) {
  const int k = stream_.ai_per_ao;
  const std::size_t n_ao =
      std::min(ao_queue_.size() / 2, std::max<std::size_t>(1, kChunkAiValues / k));
  std::vector<float> xy(ao_queue_.begin(),
                        ao_queue_.begin() + static_cast<std::ptrdiff_t>(2 * n_ao));
  ao_queue_.erase(ao_queue_.begin(), ao_queue_.begin() + static_cast<std::ptrdiff_t>(2 * n_ao));
  cv_.notify_all();  // buffer space for the writer
  if (raster_width_ == 0) {
    const double step = median_step(xy, cfg_.half_x_v, cfg_.half_y_v);
    if (step > 0) {
      const double w = 2.0 / step, wr = std::round(w);
      raster_width_ = std::clamp(std::abs(w - wr) < 0.01 ? wr : w, 16.0, 65536.0);
    }
  }
  const double raster = raster_width_ > 0 ? raster_width_ : 1024.0;
  // The coils: a first-order lag behind the AO's zero-order hold; each AI scan sees the beam
  // at the middle of its period.
  const double ai_ns = stream_.ao_period_ns / k, tau = cfg_.coil_tau_ns;
  const double a_half = tau > 0 ? std::exp(-0.5 * ai_ns / tau) : 0;
  const double a_full = a_half * a_half;
  std::vector<World::BeamPoint> pos(n_ao * static_cast<std::size_t>(k));
  double bx = beam_x_v_, by = beam_y_v_;
  for (std::size_t i = 0; i < n_ao; ++i) {
    const double vx = xy[2 * i], vy = xy[2 * i + 1];
    for (int m = 0; m < k; ++m) {
      auto& p = pos[i * static_cast<std::size_t>(k) + static_cast<std::size_t>(m)];
      p.x = static_cast<float>((vx + (bx - vx) * a_half - cfg_.centre_x_v) / cfg_.half_x_v);
      p.y = static_cast<float>((vy + (by - vy) * a_half - cfg_.centre_y_v) / cfg_.half_y_v);
      bx = vx + (bx - vx) * a_full, by = vy + (by - vy) * a_full;
    }
  }
  beam_x_v_ = bx, beam_y_v_ = by;
  target_x_v_ = xy[2 * n_ao - 2], target_y_v_ = xy[2 * n_ao - 1];
  const auto t0 = t_start_ns_ + static_cast<std::int64_t>(std::llround(
                                    static_cast<double>(ao_played_) * stream_.ao_period_ns));
  ao_played_ += n_ao;
  beam_t_ns_ = t_start_ns_ + static_cast<std::int64_t>(std::llround(
                                 static_cast<double>(ao_played_) * stream_.ao_period_ns));
  const std::uint64_t seed = mix64(cfg_.seed, chunk_++);
  std::vector<float> meas(pos.size()), clean(pos.size());
  lk.unlock();
  auto st = world_->sample_beam(pos, t0, ai_ns, raster, seed, meas, clean);
  lk.lock();
  if (st) return st;
  // The detector chain's bandwidth: a first-order low-pass on the video level, then the ADC.
  const double bw = cfg_.detector_bandwidth_hz;
  const double alpha = bw > 0 ? 1.0 - std::exp(-ai_ns * 1e-9 * 2 * M_PI * bw) : 1.0;
  if (!lp_init_) lp_meas_ = meas[0], lp_clean_ = clean[0], lp_init_ = true;
  for (std::size_t i = 0; i < meas.size(); ++i) {
    lp_meas_ += alpha * (meas[i] - lp_meas_);
    lp_clean_ += alpha * (clean[i] - lp_clean_);
    ai_ready_.push_back(to_adc_v(lp_meas_));
    if (cfg_.keep_clean) clean_ready_.push_back(to_adc_v(lp_clean_));
  }
  return {};
}

float SimDaq::to_adc_v(double level) const {
  const hw::AnalogRangeV& r = stream_.ai_range;
  const double v = cfg_.video_black_v + (cfg_.video_white_v - cfg_.video_black_v) * level;
  const double lsb = (r.max_v - r.min_v) / std::ldexp(1.0, cfg_.adc_bits);
  const double code =
      std::clamp(std::round((v - r.min_v) / lsb), 0.0, std::ldexp(1.0, cfg_.adc_bits) - 1);
  return static_cast<float>(r.min_v + code * lsb);
}

void SimDaq::stop() {
  std::lock_guard lk(mu_);
  if (running_) stopped_ = true;
  running_ = false;
  ao_queue_.clear();
  ai_ready_.clear(), clean_ready_.clear();
  cv_.notify_all();
}

core::Status SimDaq::park(std::span<const float> ao_v) {
  std::lock_guard lk(mu_);
  if (!open_) return {Errc::failed_precondition, "sim DAQ: park before open()"};
  if (running_) return {Errc::busy, "sim DAQ: park while a stream runs"};
  if (ao_v.size() != 2)
    return {Errc::invalid_argument,
            fmt::format("sim DAQ: park takes one x, y point, not {} values", ao_v.size())};
  const hw::AnalogRangeV r = prepared_ ? stream_.ao_range : cfg_.ao_range;
  if (const float* x = first_outside(ao_v, r))
    return {Errc::out_of_range,
            fmt::format("sim DAQ: park value {} V is outside the range {}..{} V", *x, r.min_v,
                        r.max_v)};
  const std::int64_t now = world_->now_ns();
  const double tau = cfg_.coil_tau_ns;
  const double a =
      tau > 0 ? std::exp(-static_cast<double>(std::max<std::int64_t>(0, now - beam_t_ns_)) / tau)
              : 0;
  beam_x_v_ = target_x_v_ + (beam_x_v_ - target_x_v_) * a;
  beam_y_v_ = target_y_v_ + (beam_y_v_ - target_y_v_) * a;
  beam_t_ns_ = now;
  target_x_v_ = ao_v[0], target_y_v_ = ao_v[1];
  return {};
}

std::size_t SimDaq::take_clean_ai(std::span<float> out) {
  std::lock_guard lk(mu_);
  const std::size_t n = std::min(out.size(), clean_taken_.size());
  std::copy_n(clean_taken_.begin(), n, out.begin());
  clean_taken_.erase(clean_taken_.begin(), clean_taken_.begin() + static_cast<std::ptrdiff_t>(n));
  return n;
}

World::BeamPoint SimDaq::beam() const {
  std::lock_guard lk(mu_);
  return {static_cast<float>((beam_x_v_ - cfg_.centre_x_v) / cfg_.half_x_v),
          static_cast<float>((beam_y_v_ - cfg_.centre_y_v) / cfg_.half_y_v)};
}

}  // namespace semservo::sim
