#include "semservo/image_server/external_scan_controller.hpp"

#include <algorithm>
#include <cmath>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

namespace semservo::image_server {

using core::Errc;
using core::Error;

namespace {

constexpr const char* kBackend = "external-scan";
/// The column's switch between its own scan and the external X/Y inputs (RemCon32: EDX/EXS?).
constexpr std::string_view kExternalScanParam = "external_scan";

/// What the scan generator does itself, whatever the column offers: the raster and its timing,
/// and rotation and beam shift, which go into the waveform (an external scan bypasses the
/// microscope's own scan generator, so the column's rotation and shift would not act on it).
const std::set<std::string, std::less<>> kGeneratorParams = {"width",
                                                             "height",
                                                             "scan_x",
                                                             "scan_y",
                                                             "scan_w",
                                                             "scan_h",
                                                             "scan_step",
                                                             "dwell_ns",
                                                             "line_repeat",
                                                             "frame_repeat",
                                                             "scan_rotation_deg",
                                                             "beam_shift_x_um",
                                                             "beam_shift_y_um",
                                                             "bit_depth"};
/// Done by the generator only when the column does not: detector offset/gain in the reducer,
/// and the magnification recorded from the microscope's panel when there is no column.
const std::set<std::string, std::less<>> kFallbackParams = {"brightness", "contrast",
                                                            "magnification"};

const hw::ParamSpec& bit_depth_spec() {
  static const hw::ParamSpec s{"bit_depth", "bit", 8, 16, true, {8, 16}, "frame bit depth"};
  return s;
}

const hw::ParamSpec* spec_for(std::string_view name) {
  if (name == "bit_depth") return &bit_depth_spec();
  return hw::find_param_spec(name);
}

/// Ms of waiting a DAQ transfer of `samples` AO samples may take.
std::chrono::milliseconds transfer_timeout(std::size_t samples, double period_ns,
                                           std::chrono::milliseconds slack) {
  const auto play_ms = static_cast<std::int64_t>(std::ceil(double(samples) * period_ns * 1e-6));
  return std::chrono::milliseconds(play_ms) + slack;
}

}  // namespace

/// Everything one frame is scanned with, taken under the lock at scan start.
struct ExternalScanController::Snapshot {
  scan::ScanSettings s;
  core::FrameHeader h;
  double magnification = 0;
};

ExternalScanController::ExternalScanController(std::unique_ptr<hw::StreamingDaq> daq,
                                               std::unique_ptr<hw::Column> column,
                                               ExternalScanOptions opts)
    : daq_(std::move(daq)),
      column_(std::move(column)),
      o_(std::move(opts)),
      curve_(o_.focus_curve_z0_mm) {
  if (!daq_) throw std::invalid_argument("external-scan: no DAQ");
  if (column_)
    for (auto& p : column_->params()) column_params_.insert(p);
  local_ = {{"width", 512},
            {"height", 512},
            {"scan_x", 0},
            {"scan_y", 0},
            {"scan_w", 0},
            {"scan_h", 0},
            {"scan_step", 1},
            {"dwell_ns", 1000},
            {"line_repeat", 1},
            {"frame_repeat", 1},
            {"scan_rotation_deg", 0},
            {"beam_shift_x_um", 0},
            {"beam_shift_y_um", 0},
            {"bit_depth", 8},
            {"brightness", 50},
            {"contrast", 50},
            {"magnification", 10000}};
}

ExternalScanController::~ExternalScanController() {
  if (daq_ && daq_->is_open()) daq_->stop();
  // Hand the scan back to the microscope.
  if (column_ready_ && column_params_.count(kExternalScanParam)) {
    std::lock_guard lk(column_mu_);
    if (auto st = column_->set(kExternalScanParam, 0))
      spdlog::warn("{}: {} stays on external scan: {}", kBackend, column_->name(), st.message());
  }
}

std::string ExternalScanController::name() const {
  return fmt::format("{} ({}; {})", kBackend, daq_->name(),
                     column_ ? column_->name() : "no column");
}

ExternalScanController::Route ExternalScanController::route(std::string_view name) const {
  if (kGeneratorParams.count(name)) return Route::generator;
  if (column_params_.count(name)) return Route::column;
  if (name == "focus_step" && column_params_.count("wd_mm")) return Route::focus_curve;
  if (kFallbackParams.count(name)) return Route::generator;
  return Route::none;
}

core::Error ExternalScanController::refused(std::string_view name) const {
  if (!spec_for(name))
    return {Errc::not_found, fmt::format("{}: unknown parameter '{}' (semservo get all lists them)",
                                         kBackend, name)};
  if (!column_)
    return {Errc::unimplemented,
            fmt::format("{}: {} is not available: no column driver is connected (--column none) "
                        "and the external scan generator cannot set it",
                        kBackend, name)};
  return {Errc::unimplemented,
          fmt::format("{}: {} is not available: {} does not set it and the external scan "
                      "generator cannot",
                      kBackend, name, column_->name())};
}

core::Error ExternalScanController::daq_error(const core::Error& e) const {
  return {e.code, fmt::format("{}: DAQ {}: {}", kBackend, daq_->name(), e.message())};
}

std::int64_t ExternalScanController::now_ns() const {
  if (o_.now_ns) return o_.now_ns();
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::steady_clock::now().time_since_epoch())
      .count();
}

double ExternalScanController::field_width_um(double magnification) const {
  return o_.field_width_um_at_mag1 / std::max(magnification, 1e-9);
}

scan::DaqTiming ExternalScanController::timing() const {
  const auto caps = daq_->capabilities();
  scan::DaqTiming t;
  t.min_ao_period_ns = caps.min_ao_period_ns;
  t.min_ai_period_ns = caps.min_ai_period_ns;
  t.period_quantum_ns = caps.period_quantum_ns > 0 ? caps.period_quantum_ns : 1;
  // A block is preloaded whole at the stream's start: it must fit the device's AO buffer.
  const std::size_t n_ao = std::max<std::size_t>(1, o_.stream.ao_channels.size());
  if (caps.buffer_samples >= n_ao)
    t.max_block_samples = std::min(t.max_block_samples, caps.buffer_samples / n_ao);
  return t;
}

core::Status ExternalScanController::open_daq() {
  if (auto st = daq_->open()) return daq_error(st);
  // The first dwell the DAQ can play (at least 1 us): a frame scans before anyone sets one.
  const auto t = timing();
  const double shortest = std::max(t.min_ao_period_ns, o_.oversampling * t.min_ai_period_ns);
  std::map<std::string, double, std::less<>> settings;
  {
    std::lock_guard lk(mu_);
    local_["dwell_ns"] = std::max(local_["dwell_ns"],
                                  std::ceil(shortest / t.period_quantum_ns) * t.period_quantum_ns);
    settings = local_;
  }
  if (o_.on_scan_setting)
    for (const auto& [name, v] : settings)
      if (kGeneratorParams.count(name)) o_.on_scan_setting(name, v);
  return {};
}

core::Status ExternalScanController::connect_column() {
  {
    std::lock_guard lk(mu_);
    if (!column_ || column_ready_) return {};
  }
  std::map<std::string, double, std::less<>> read;
  {
    std::lock_guard lk(column_mu_);
    last_connect_attempt_ = std::chrono::steady_clock::now();
    if (auto st = column_->connect())
      return {st.code, fmt::format("{}: column {}: {}", kBackend, column_->name(), st.message())};
    // The microscope takes its scan from the external X/Y inputs while semservo scans.
    if (column_params_.count(kExternalScanParam))
      if (auto st = column_->set(kExternalScanParam, 1))
        return {st.code, fmt::format("{}: cannot switch {} to external scan: {}", kBackend,
                                     column_->name(), st.message())};
    for (const auto& p : column_params_) {
      auto v = column_->get(p);
      if (v)
        read[p] = *v;
      else
        spdlog::warn("{}: cannot read {} from {}: {}", kBackend, p, column_->name(),
                     v.error().message());
    }
  }
  if (!read.count("magnification"))
    return {Errc::unavailable, fmt::format("{}: column {} did not report the magnification",
                                           kBackend, column_->name())};
  std::lock_guard lk(mu_);
  column_cache_ = std::move(read);
  if (auto it = column_cache_.find("wd_mm"); it != column_cache_.end())
    focus_step_ = std::round(curve_.step_for_wd(it->second));
  column_ready_ = true;
  spdlog::info("{}: column {} connected", kBackend, column_->name());
  return {};
}

core::Status ExternalScanController::column_ready() {
  {
    std::lock_guard lk(mu_);
    if (!column_ || column_ready_) return {};
  }
  // Until the column has told its magnification no frame can be scaled: retry once a second.
  if (std::chrono::steady_clock::now() - last_connect_attempt_ < std::chrono::seconds(1))
    return {Errc::unavailable, last_column_error_};
  auto st = connect_column();
  if (st) last_column_error_ = st.message();
  return st;
}

double ExternalScanController::magnification_locked() const {
  auto it = column_cache_.find("magnification");
  return it != column_cache_.end() ? it->second : local_.at("magnification");
}

scan::ScanSettings ExternalScanController::settings_locked(double mag) const {
  auto v = [&](const char* k) { return local_.at(k); };
  auto i = [&](const char* k) { return static_cast<int>(local_.at(k)); };
  scan::ScanSettings s;
  s.area = {i("width"),  i("height"), i("scan_x"),    i("scan_y"),
            i("scan_w"), i("scan_h"), i("scan_step"), i("scan_step")};
  s.dwell_ns = v("dwell_ns");
  s.line_repeat = i("line_repeat");
  s.frame_repeat = i("frame_repeat");
  s.oversampling = o_.oversampling;
  s.rotation_deg = v("scan_rotation_deg");
  const double half_um = field_width_um(mag) / 2;
  s.shift = {v("beam_shift_x_um") / half_um, v("beam_shift_y_um") / half_um};
  s.settle_ns = o_.settle_ns;
  s.frame_settle_ns = o_.frame_settle_ns;
  s.settle_run_up = o_.settle_run_up;
  s.serpentine = o_.serpentine;
  s.bit_depth = i("bit_depth");
  if (!column_params_.count("brightness")) s.offset = (v("brightness") - 50) / 100.0;
  if (!column_params_.count("contrast")) s.gain = std::pow(10.0, (v("contrast") - 50) / 50.0);
  return s;
}

core::Status ExternalScanController::check_plan(const scan::ScanSettings& s,
                                                double magnification) const {
  auto plan = scan::ScanPlan::make(s, o_.field.at(magnification), o_.safe, timing());
  if (!plan) return {plan.error().code, fmt::format("{}: {}", kBackend, plan.error().message())};
  return {};
}

core::Result<double> ExternalScanController::get(std::string_view name) const {
  const Route r = route(name);
  if (r == Route::none) return refused(name);
  {
    std::lock_guard lk(mu_);
    if (r == Route::focus_curve) return focus_step_;
    if (r == Route::generator) return local_.at(std::string(name));
    if (auto it = column_cache_.find(name); it != column_cache_.end()) return it->second;
  }
  std::lock_guard lk(column_mu_);  // never read at connect: ask the column now
  return column_->get(name);
}

core::Status ExternalScanController::set(std::string_view name, double value) {
  const hw::ParamSpec* spec = spec_for(name);
  if (!spec) return refused(name);
  if (auto st = hw::validate_param(*spec, value)) return st;
  switch (route(name)) {
    case Route::generator:
      return set_generator(name, value);
    case Route::column:
      return set_column(name, value);
    case Route::focus_curve: {
      const double wd = curve_.wd_mm(value);
      if (auto st = set_column("wd_mm", wd)) return st;
      std::lock_guard lk(mu_);
      focus_step_ = value;
      return {};
    }
    case Route::none:
      break;
  }
  return refused(name);
}

core::Status ExternalScanController::set_generator(std::string_view name, double value) {
  {
    std::lock_guard lk(mu_);
    const double before = local_.at(std::string(name));
    local_[std::string(name)] = value;
    const double mag = magnification_locked();
    if (auto st = check_plan(settings_locked(mag), mag)) {
      local_[std::string(name)] = before;  // a refused value changes nothing
      return st;
    }
    ++generation_;
  }
  if (o_.on_scan_setting) o_.on_scan_setting(name, value);
  return {};
}

core::Status ExternalScanController::set_column(std::string_view name, double value) {
  if (auto st = connect_column()) return st;  // a set before the server started
  if (name == "magnification") {
    // The field at the new magnification must stay inside the scan inputs' safe range.
    std::lock_guard lk(mu_);
    if (auto st = check_plan(settings_locked(value), value)) return st;
  }
  {
    std::lock_guard lk(column_mu_);
    if (auto st = column_->set(name, value))
      return {st.code, fmt::format("{}: {}", kBackend, st.message())};
  }
  std::lock_guard lk(mu_);
  column_cache_[std::string(name)] = value;
  if (name == "wd_mm") focus_step_ = std::round(curve_.step_for_wd(value));
  ++generation_;
  return {};
}

std::uint64_t ExternalScanController::settings_generation() const {
  std::lock_guard lk(mu_);
  return generation_;
}

std::uint64_t ExternalScanController::next_sequence() const {
  std::lock_guard lk(mu_);
  return sequence_;
}

void ExternalScanController::interrupt() { interrupted_ = true; }

ExternalScanController::Snapshot ExternalScanController::snapshot() {
  std::lock_guard lk(mu_);
  Snapshot sn;
  sn.magnification = magnification_locked();
  sn.s = settings_locked(sn.magnification);
  auto col = [&](const char* k, double fallback) {
    auto it = column_cache_.find(k);
    return it != column_cache_.end() ? it->second : fallback;
  };
  auto loc = [&](const char* k) { return local_.at(k); };
  core::FrameHeader& h = sn.h;
  h.sequence = sequence_++;
  h.settings_generation = generation_;
  h.bit_depth = sn.s.bit_depth;
  h.dwell_ns = sn.s.dwell_ns;
  h.magnification = sn.magnification;
  h.wd_mm = col("wd_mm", 0);
  h.focus_step = static_cast<int>(focus_step_);
  h.scan_rotation_deg = sn.s.rotation_deg;
  h.line_repeat = sn.s.line_repeat;
  h.frame_repeat = sn.s.frame_repeat;
  h.beam_kv = col("beam_kv", 0);
  h.probe_current_pa = col("probe_current_pa", 0);
  h.brightness = col("brightness", loc("brightness"));
  h.contrast = col("contrast", loc("contrast"));
  h.stigmator_x = col("stigmator_x", 0);
  h.stigmator_y = col("stigmator_y", 0);
  h.aperture_um = col("aperture_um", 0);
  const auto& a = sn.s.area;
  h.raster_width = a.width;
  h.raster_height = a.height;
  h.scan_x = a.x_offset;
  h.scan_y = a.y_offset;
  h.scan_w = static_cast<int>(loc("scan_w"));
  h.scan_h = static_cast<int>(loc("scan_h"));
  h.scan_step = a.x_step;
  h.pixel_size_nm = field_width_um(sn.magnification) / a.width * a.x_step * 1e3;
  h.beam_shift_x_um = loc("beam_shift_x_um");
  h.beam_shift_y_um = loc("beam_shift_y_um");
  if (o_.stage_um) h.stage = o_.stage_um();
  return sn;
}

core::Status ExternalScanController::reopen_daq_if_needed() {
  if (!daq_failed_ && daq_->is_open()) return {};
  daq_->stop();
  daq_->close();
  if (auto st = daq_->open()) return daq_error(st);
  daq_failed_ = false;
  spdlog::info("{}: DAQ {} reopened", kBackend, daq_->name());
  return {};
}

core::Result<core::FramePtr> ExternalScanController::acquire() {
  if (interrupted_) return Error(Errc::cancelled, fmt::format("{}: interrupted", kBackend));
  if (auto st = column_ready()) return st;
  if (auto st = reopen_daq_if_needed()) return st;
  Snapshot sn = snapshot();
  auto plan = scan::ScanPlan::make(sn.s, o_.field.at(sn.magnification), o_.safe, timing());
  if (!plan)
    return Error(plan.error().code, fmt::format("{}: {}", kBackend, plan.error().message()));
  sn.h.width = plan->out_width();
  sn.h.height = plan->out_height();
  sn.h.dwell_ns = plan->ao_period_ns();
  const std::int64_t t0 = now_ns();
  auto image = scan_frame(*plan);
  // Park whatever happened: the DAQ cannot blank, so the beam waits at the frame's first point.
  const auto park = plan->park_v();
  if (auto st = daq_->park(park); st && !interrupted_)
    spdlog::warn("{}: cannot park the beam: {}", kBackend, st.message());
  if (!image) return image.error();
  sn.h.scan_start_ns = t0;
  sn.h.scan_end_ns = std::max(now_ns(), t0 + static_cast<std::int64_t>(plan->frame_time_ns()));
  auto f = std::make_shared<core::Frame>();
  f->header = sn.h;
  f->image = std::move(image).value();
  return core::FramePtr(std::move(f));
}

core::Result<cv::Mat> ExternalScanController::scan_frame(const scan::ScanPlan& plan) {
  hw::DaqStreamConfig want = o_.stream;
  want.ao_period_ns = plan.ao_period_ns();
  want.ai_per_ao = plan.ai_per_ao();
  want.ao_samples = plan.total_ao_samples();
  auto got = daq_->prepare(want);
  if (!got) return daq_error(got.error());
  if (std::abs(got->ao_period_ns - plan.ao_period_ns()) > 1e-6 || got->ai_per_ao != want.ai_per_ao)
    return Error(Errc::failed_precondition,
                 fmt::format("{}: DAQ {} runs {} ns x {} where the scan needs {} ns x {}", kBackend,
                             daq_->name(), got->ao_period_ns, got->ai_per_ao, want.ao_period_ns,
                             want.ai_per_ao));
  const bool no_video_range = o_.video_max_v <= o_.video_min_v;
  scan::PixelReducer reducer(plan, no_video_range ? got->ai_range.min_v : o_.video_min_v,
                             no_video_range ? got->ai_range.max_v : o_.video_max_v);
  reducer.begin_frame();
  if (auto st = play(plan, reducer)) {
    daq_->stop();
    if (interrupted_) return Error(Errc::cancelled, fmt::format("{}: interrupted", kBackend));
    daq_failed_ = true;  // the next frame reopens the device
    return st;
  }
  daq_->stop();
  return reducer.finish();
}

// The writer thread streams the waveform block by block while this thread reads the detector
// samples of each block and reduces them; both wait in slices short enough to notice
// interrupt() promptly.
// long-function: the writer, the reader and their shared failure state read best together
core::Status ExternalScanController::play(const scan::ScanPlan& plan, scan::PixelReducer& reducer) {
  const int blocks = plan.blocks(), passes = plan.settings().frame_repeat;
  const std::size_t n_ao = o_.stream.ao_channels.size(), n_ai = o_.stream.ai_channels.size();
  const double period = plan.ao_period_ns();
  // Slices of at most ~20 ms of samples between checks of the interrupt flag.
  const std::size_t slice = std::max<std::size_t>(1, static_cast<std::size_t>(20e6 / period));
  auto block_xy = [&](int b) {
    std::vector<float> xy(2 * plan.block_ao_samples(b));
    plan.waveform(b, xy);
    if (n_ao == 2) return xy;
    std::vector<float> out(n_ao * plan.block_ao_samples(b), 0.f);  // extra AO channels at 0 V
    for (std::size_t k = 0; k < plan.block_ao_samples(b); ++k) {
      out[k * n_ao] = xy[2 * k];
      out[k * n_ao + 1] = xy[2 * k + 1];
    }
    return out;
  };
  if (auto st = daq_->start(block_xy(0))) return daq_error(st);
  std::mutex fail_mu;
  core::Status writer_status;
  std::atomic<bool> stop_writer{false};
  std::thread writer([&] {
    for (int k = 1; k < passes * blocks && !stop_writer && !interrupted_; ++k) {
      const auto xy = block_xy(k % blocks);
      for (std::size_t i = 0; i < xy.size() && !stop_writer && !interrupted_; i += slice * n_ao) {
        const std::size_t n = std::min(slice * n_ao, xy.size() - i);
        auto st = daq_->write_ao(std::span<const float>(xy).subspan(i, n),
                                 transfer_timeout(n / n_ao, period, o_.io_timeout));
        if (st) {
          std::lock_guard lk(fail_mu);
          writer_status = daq_error(st);
          return;
        }
      }
    }
  });
  core::Status status;
  std::vector<float> ai, se;
  for (int k = 0; k < passes * blocks && !status; ++k) {
    const int b = k % blocks;
    const std::size_t per_ao = static_cast<std::size_t>(plan.ai_per_ao()) * n_ai;
    ai.resize(plan.block_ao_samples(b) * per_ao);
    for (std::size_t i = 0; i < ai.size(); i += slice * per_ao) {
      if (interrupted_) {
        status = Error(Errc::cancelled, fmt::format("{}: interrupted", kBackend));
        break;
      }
      {
        std::lock_guard lk(fail_mu);
        if (writer_status) {
          status = writer_status;
          break;
        }
      }
      const std::size_t n = std::min(slice * per_ao, ai.size() - i);
      if (auto st = daq_->read_ai(std::span<float>(ai).subspan(i, n),
                                  transfer_timeout(n / per_ao, period, o_.io_timeout))) {
        status = daq_error(st);
        break;
      }
    }
    if (status) break;
    se.resize(ai.size() / n_ai);  // the first AI channel is the SE detector
    for (std::size_t i = 0; i < se.size(); ++i) se[i] = ai[i * n_ai];
    reducer.accumulate(k / blocks, b, se);
  }
  stop_writer = true;
  if (status) daq_->stop();  // frees a writer waiting for buffer space
  writer.join();
  if (!status) {
    std::lock_guard lk(fail_mu);
    status = writer_status;
  }
  return status;
}

}  // namespace semservo::image_server
