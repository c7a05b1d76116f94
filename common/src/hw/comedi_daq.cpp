// The comedi DAQ: reads the board into a ComediBoard, runs the planned AI/AO command pair, moves
// samples through read()/write() on the comedi file with poll() deadlines.
#include "semservo/hw/comedi_daq.hpp"

#include <comedilib.h>
#include <fcntl.h>
#include <fmt/format.h>
#include <poll.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <iterator>
#include <mutex>
#include <optional>
#include <tuple>

namespace semservo::hw {

using core::Errc;
using core::Error;
using Clock = std::chrono::steady_clock;

static_assert(comedi_const::trig_none == TRIG_NONE && comedi_const::trig_now == TRIG_NOW &&
              comedi_const::trig_follow == TRIG_FOLLOW && comedi_const::trig_timer == TRIG_TIMER &&
              comedi_const::trig_count == TRIG_COUNT && comedi_const::trig_ext == TRIG_EXT &&
              comedi_const::trig_int == TRIG_INT);
static_assert(comedi_const::aref_ground == AREF_GROUND && comedi_const::aref_diff == AREF_DIFF);
static_assert(comedi_const::cmdf_write == CMDF_WRITE && comedi_const::sdf_lsampl == SDF_LSAMPL &&
              comedi_const::sdf_soft_calibrated == SDF_SOFT_CALIBRATED);
static_assert(comedi_cr_pack(5, 3, AREF_DIFF) == CR_PACK(5, 3, AREF_DIFF));

namespace {

std::string comedi_error_text() {
  const int e = comedi_errno();
  return fmt::format("{} (errno {})", comedi_strerror(e), e);
}

// comedi_cmd and ComediCmd share their scalar fields' names.
template <class Cmd>
auto cmd_fields(Cmd& c) {
  return std::tie(c.subdev, c.flags, c.start_src, c.start_arg, c.scan_begin_src, c.scan_begin_arg,
                  c.convert_src, c.convert_arg, c.scan_end_src, c.scan_end_arg, c.stop_src,
                  c.stop_arg);
}

// The result points into c.chanlist: c must outlive it.
comedi_cmd to_comedi(ComediCmd& c) {
  comedi_cmd out{};
  cmd_fields(out) = cmd_fields(c);
  out.chanlist = c.chanlist.empty() ? nullptr : c.chanlist.data();
  out.chanlist_len = static_cast<unsigned>(c.chanlist.size());
  return out;
}

ComediCmd from_comedi(const comedi_cmd& c, std::vector<unsigned> chanlist) {
  ComediCmd out;
  cmd_fields(out) = cmd_fields(c);
  out.chanlist = std::move(chanlist);
  return out;
}

ComediGenericTimed timed_on(comedi_t* dev, int subdevice) {
  return [dev, subdevice](unsigned nchan, unsigned period_ns) -> std::optional<ComediCmd> {
    comedi_cmd c{};
    if (comedi_get_cmd_generic_timed(dev, static_cast<unsigned>(subdevice), &c, nchan, period_ns) <
        0)
      return std::nullopt;
    return from_comedi(c, {});
  };
}

Error open_error(const std::string& path, int e) {
  std::string hint;
  Errc code = Errc::unavailable;
  if (e == ENOENT) {
    code = Errc::not_found;
    hint =
        "no such device file: load the board's comedi driver (or comedi_config it) and check "
        "the path";
  } else if (e == EACCES || e == EPERM) {
    code = Errc::permission_denied;
    hint = "add the user to the group owning the device file (udev rule, docs/instruments.md)";
  } else if (e == ENODEV || e == ENXIO) {
    hint = "the device file exists but no board is attached (comedi_config)";
  }
  return {code, fmt::format("comedi {}: cannot open: {} (errno {}){}{}", path, comedi_strerror(e),
                            e, hint.empty() ? "" : "; ", hint)};
}

ComediSubdevice read_subdevice(comedi_t* dev, int index) {
  ComediSubdevice s;
  s.index = index;
  if (index < 0) return s;
  const auto sub = static_cast<unsigned>(index);
  s.n_channels = std::max(0, comedi_get_n_channels(dev, sub));
  s.maxdata = comedi_get_maxdata(dev, sub, 0);
  s.flags = static_cast<unsigned>(std::max(0, comedi_get_subdevice_flags(dev, sub)));
  const int n_ranges = std::max(0, comedi_get_n_ranges(dev, sub, 0));
  for (int r = 0; r < n_ranges; ++r) {
    const comedi_range* cr = comedi_get_range(dev, sub, 0, static_cast<unsigned>(r));
    if (cr && cr->unit == UNIT_volt)
      s.ranges.push_back({cr->min, cr->max});
    else
      s.ranges.push_back({std::nan(""), std::nan("")});
  }
  s.buffer_bytes = static_cast<std::size_t>(std::max(0, comedi_get_buffer_size(dev, sub)));
  return s;
}

std::optional<ComediPolynomial> softcal(const comedi_calibration_t* cal, const ComediSubdevice& s,
                                        unsigned chan, unsigned range,
                                        comedi_conversion_direction dir) {
  comedi_polynomial_t p{};
  if (comedi_get_softcal_converter(static_cast<unsigned>(s.index), chan, range, dir, cal, &p) < 0)
    return std::nullopt;
  ComediPolynomial out;
  std::copy(std::begin(p.coefficients), std::end(p.coefficients), std::begin(out.coefficients));
  out.expansion_origin = p.expansion_origin;
  out.order = p.order;
  return out;
}

}  // namespace

struct ComediDaq::Impl {
  std::string path;
  comedi_t* dev = nullptr;
  int fd = -1;
  ComediBoard board;
  comedi_calibration_t* calibration = nullptr;
  std::optional<ComediStreamPlan> plan;
  std::vector<ComediConverter> ao_conv, ai_conv;
  std::atomic<bool> running{false};
  std::mutex write_mu, read_mu;
  std::vector<std::byte> write_buf, read_buf;

  std::string label() const { return dev ? board.label() : "comedi " + path; }
  Error not_open(const char* op) const {
    return {Errc::failed_precondition,
            fmt::format("comedi {}: {} before open() (the device is not open)", path, op)};
  }

  core::Status read_board();
  void probe_timing();
  void load_calibration();
  ComediConverter converter(const ComediSubdevice& s, int chan, int range) const;
  core::Status test_cmd(ComediCmd& cmd, const char* what) const;
  core::Status transfer(std::byte* data, std::size_t size, bool to_device,
                        Clock::time_point deadline);
  core::Status encode_and_write(std::span<const float> ao_v, Clock::time_point deadline);
  core::Status trigger();
};

core::Status ComediDaq::Impl::read_board() {
  board = {};
  board.path = path;
  if (const char* d = comedi_get_driver_name(dev)) board.driver = d;
  if (const char* b = comedi_get_board_name(dev)) board.board_name = b;
  board.ai = read_subdevice(dev, comedi_find_subdevice_by_type(dev, COMEDI_SUBD_AI, 0));
  board.ao = read_subdevice(dev, comedi_find_subdevice_by_type(dev, COMEDI_SUBD_AO, 0));
  if (board.ai.index < 0) return {Errc::not_found, board.label() + ": no analog input subdevice"};
  if (board.ao.index < 0 && !board.is_comedi_test())
    return {Errc::not_found, board.label() + ": no analog output subdevice"};
  // read()/write() on the file reach the default read/write subdevices: make them AI and AO.
  if (comedi_get_read_subdevice(dev) != board.ai.index &&
      comedi_set_read_subdevice(dev, static_cast<unsigned>(board.ai.index)) < 0)
    return {Errc::unavailable, fmt::format("{}: cannot stream from AI subdevice {}: {}",
                                           board.label(), board.ai.index, comedi_error_text())};
  if (!board.is_comedi_test() && comedi_get_write_subdevice(dev) != board.ao.index &&
      comedi_set_write_subdevice(dev, static_cast<unsigned>(board.ao.index)) < 0)
    return {Errc::unavailable, fmt::format("{}: cannot stream to AO subdevice {}: {}",
                                           board.label(), board.ao.index, comedi_error_text())};
  return {};
}

void ComediDaq::Impl::probe_timing() {
  const auto ai = timed_on(dev, board.ai.index);
  board.min_ai_period_ns.assign(1, 0.0);
  for (int n = 1; n <= std::min(board.ai.n_channels, 16); ++n) {
    auto p = probe_comedi_min_period(ai, static_cast<unsigned>(n), board.label() + " AI");
    board.min_ai_period_ns.push_back(p ? *p : 0.0);
  }
  if (auto q = probe_comedi_period_quantum(ai, 1, board.label() + " AI")) {
    board.period_quantum_ns = *q;
  }
  board.min_ao_period_ns.assign(1, 0.0);
  if (board.ao.index >= 0 && !board.is_comedi_test()) {
    const auto ao = timed_on(dev, board.ao.index);
    for (int n = 1; n <= std::min(board.ao.n_channels, 8); ++n) {
      auto p = probe_comedi_min_period(ao, static_cast<unsigned>(n), board.label() + " AO");
      board.min_ao_period_ns.push_back(p ? *p : 0.0);
    }
    auto mx = probe_comedi_max_period(ao, std::min(2u, static_cast<unsigned>(board.ao.n_channels)),
                                      board.label() + " AO");
    board.max_ao_period_ns = mx ? *mx : 0.0;
  }
  // The longest command: what command_test leaves of a 0xFFFFFFFF stop count.
  board.max_command_scans = 0xFFFFFFFFu;
  if (auto cmd = ai(1, 1)) {
    cmd->stop_src = TRIG_COUNT;
    cmd->stop_arg = 0xFFFFFFFFu;
    cmd->chanlist = {CR_PACK(0, 0, AREF_DIFF)};
    comedi_cmd c = to_comedi(*cmd);
    if (comedi_command_test(dev, &c) >= 0 && comedi_command_test(dev, &c) == 0)
      board.max_command_scans = c.stop_arg;
  }
}

void ComediDaq::Impl::load_calibration() {
  if (!((board.ai.flags | board.ao.flags) & SDF_SOFT_CALIBRATED)) return;
  char* file = comedi_get_default_calibration_path(dev);
  if (file && ::access(file, R_OK) == 0) calibration = comedi_parse_calibration_file(file);
  std::free(file);
}

ComediConverter ComediDaq::Impl::converter(const ComediSubdevice& s, int chan, int range) const {
  ComediConverter c(s.ranges[static_cast<std::size_t>(range)], s.maxdata);
  if (calibration && (s.flags & SDF_SOFT_CALIBRATED)) {
    const auto ch = static_cast<unsigned>(chan);
    const auto r = static_cast<unsigned>(range);
    c.set_calibration(softcal(calibration, s, ch, r, COMEDI_TO_PHYSICAL),
                      softcal(calibration, s, ch, r, COMEDI_FROM_PHYSICAL));
  }
  return c;
}

// comedi's protocol: command_test twice, the second must accept the command unchanged.
core::Status ComediDaq::Impl::test_cmd(ComediCmd& cmd, const char* what) const {
  const ComediCmd planned = cmd;
  comedi_cmd c = to_comedi(cmd);
  int rc = comedi_command_test(dev, &c);
  if (rc > 0) rc = comedi_command_test(dev, &c);
  ComediCmd tested = from_comedi(c, cmd.chanlist);
  if (rc < 0)
    return {Errc::unavailable,
            fmt::format("{}: {} command refused: {}", board.label(), what, comedi_error_text())};
  // The inner conversion period is the driver's to choose; everything else must hold.
  ComediCmd compare = tested;
  compare.convert_arg = planned.convert_arg;
  if (rc != 0 || !(compare == planned))
    return {Errc::out_of_range,
            fmt::format("{}: {} command not accepted as planned (command_test {}): {}",
                        board.label(), what, rc, describe_comedi_cmd_change(planned, tested))};
  cmd = tested;
  return {};
}

// Moves `size` bytes to (AO, write()) or from (AI, read()) the comedi file, waiting with poll()
// until `deadline`; the file is non-blocking, so nothing waits longer.
core::Status ComediDaq::Impl::transfer(std::byte* data, std::size_t size, bool to_device,
                                       Clock::time_point deadline) {
  const char* what = to_device ? "AO write" : "AI read";
  std::size_t done = 0;
  while (done < size) {
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
    pollfd p{fd, static_cast<short>(to_device ? POLLOUT : POLLIN), 0};
    const int pr = ::poll(&p, 1, static_cast<int>(std::max<long long>(0, left.count())));
    if (pr == 0)
      return {Errc::timeout, fmt::format("{}: {} timed out after {} of {} bytes", board.label(),
                                         what, done, size)};
    if (pr < 0 && errno != EINTR)
      return {Errc::unavailable, fmt::format("{}: poll: {}", board.label(), std::strerror(errno))};
    const ssize_t n =
        to_device ? ::write(fd, data + done, size - done) : ::read(fd, data + done, size - done);
    if (n > 0) {
      done += static_cast<std::size_t>(n);
    } else if (n == 0) {
      return {Errc::unavailable, fmt::format("{}: {}: the stream ended after {} of {} bytes",
                                             board.label(), what, done, size)};
    } else if (errno != EAGAIN && errno != EINTR) {
      const char* hint = errno != EPIPE ? ""
                         : to_device    ? " (AO buffer underrun)"
                                        : " (AI buffer overrun)";
      return {Errc::unavailable,
              fmt::format("{}: {} failed after {} of {} bytes: {}{}", board.label(), what, done,
                          size, std::strerror(errno), hint)};
    }
  }
  return {};
}

core::Status ComediDaq::Impl::encode_and_write(std::span<const float> ao_v,
                                               Clock::time_point deadline) {
  const std::size_t bytes = board.ao.sample_bytes();
  const std::size_t chunk = std::max<std::size_t>(1, plan->buffers.write_chunk_values);
  for (std::size_t at = 0; at < ao_v.size(); at += chunk) {
    const auto part = ao_v.subspan(at, std::min(chunk, ao_v.size() - at));
    write_buf.resize(part.size() * bytes);
    encode_comedi_samples(part, ao_conv, bytes, write_buf);
    if (auto st = transfer(write_buf.data(), write_buf.size(), true, deadline)) return st;
  }
  return {};
}

// AO first (armed to start on the AI start), then AI, whose start starts both.
core::Status ComediDaq::Impl::trigger() {
  if (plan->ao_cmd) {
    const auto ao = static_cast<unsigned>(board.ao.index);
    // Kernels 3.15-4.7 want the trigger number 18, older ones 0; from 4.8 either works.
    if (comedi_internal_trigger(dev, ao, comedi_const::ni_ai_start1) < 0 &&
        comedi_internal_trigger(dev, ao, 0) < 0)
      return {Errc::unavailable, fmt::format("{}: AO internal trigger failed: {}", board.label(),
                                             comedi_error_text())};
  }
  if (plan->ai_cmd.start_src == TRIG_INT &&
      comedi_internal_trigger(dev, static_cast<unsigned>(board.ai.index), 0) < 0)
    return {Errc::unavailable,
            fmt::format("{}: AI internal trigger failed: {}", board.label(), comedi_error_text())};
  return {};
}

ComediDaq::ComediDaq(std::string device_path) : impl_(std::make_unique<Impl>()) {
  impl_->path = std::move(device_path);
}

ComediDaq::~ComediDaq() { close(); }

std::string ComediDaq::name() const { return "comedi " + impl_->path; }
bool ComediDaq::is_open() const { return impl_->dev != nullptr; }
const ComediBoard& ComediDaq::board() const { return impl_->board; }
const ComediStreamPlan* ComediDaq::plan() const { return impl_->plan ? &*impl_->plan : nullptr; }

core::Status ComediDaq::open() {
  Impl& m = *impl_;
  if (m.dev) return {};
  errno = 0;
  m.dev = comedi_open(m.path.c_str());
  if (!m.dev) return open_error(m.path, errno ? errno : comedi_errno());
  m.fd = comedi_fileno(m.dev);
  if (auto st = m.read_board()) {
    close();
    return st;
  }
  if (m.fd < 0 || ::fcntl(m.fd, F_SETFL, ::fcntl(m.fd, F_GETFL) | O_NONBLOCK) < 0) {
    close();
    return {Errc::unavailable,
            fmt::format("comedi {}: cannot make the device file non-blocking", m.path)};
  }
  m.probe_timing();
  m.load_calibration();
  return {};
}

void ComediDaq::close() {
  Impl& m = *impl_;
  if (!m.dev) return;
  stop();
  if (m.calibration) comedi_cleanup_calibration(m.calibration);
  m.calibration = nullptr;
  comedi_close(m.dev);
  m.dev = nullptr;
  m.fd = -1;
  m.plan.reset();
}

DaqCapabilities ComediDaq::capabilities() const {
  const Impl& m = *impl_;
  DaqCapabilities c;
  c.device = m.label();
  if (!m.dev) return c;
  const ComediBoard& b = m.board;
  c.ao_channels = b.is_comedi_test() ? 0 : b.ao.n_channels;
  c.ai_channels = b.ai.n_channels;
  auto volts = [](const std::vector<AnalogRangeV>& rs) {
    std::vector<AnalogRangeV> out;
    std::copy_if(rs.begin(), rs.end(), std::back_inserter(out),
                 [](const AnalogRangeV& r) { return r.max_v > r.min_v; });
    return out;
  };
  c.ao_ranges = volts(b.ao.ranges);
  c.ai_ranges = volts(b.ai.ranges);
  const std::size_t n_ao = m.plan ? m.plan->config.ao_channels.size() : 2;
  const std::size_t n_ai = m.plan ? m.plan->config.ai_channels.size() : 1;
  auto at = [](const std::vector<double>& v, std::size_t n) { return n < v.size() ? v[n] : 0.0; };
  c.min_ao_period_ns = at(b.min_ao_period_ns, n_ao);
  c.min_ai_period_ns = at(b.min_ai_period_ns, n_ai);
  c.period_quantum_ns = b.period_quantum_ns;
  c.buffer_samples = b.ao.index >= 0 ? b.ao.buffer_bytes / b.ao.sample_bytes() : 0;
  return c;
}

core::Result<DaqStreamConfig> ComediDaq::prepare(const DaqStreamConfig& want) {
  Impl& m = *impl_;
  if (!m.dev) return m.not_open("prepare");
  if (m.running) return Error{Errc::busy, m.label() + ": prepare while a stream runs; stop() it"};
  auto plan = plan_comedi_stream(m.board, want);
  if (!plan) return plan.error();
  if (auto st = m.test_cmd(plan->ai_cmd, "AI")) return st;
  if (plan->ao_cmd)
    if (auto st = m.test_cmd(*plan->ao_cmd, "AO")) return st;
  m.ao_conv.clear();
  m.ai_conv.clear();
  if (plan->ao_range_index >= 0)
    for (const int ch : plan->config.ao_channels)
      m.ao_conv.push_back(m.converter(m.board.ao, ch, plan->ao_range_index));
  for (const int ch : plan->config.ai_channels)
    m.ai_conv.push_back(m.converter(m.board.ai, ch, plan->ai_range_index));
  m.plan = std::move(plan).value();
  return m.plan->config;
}

core::Status ComediDaq::start(std::span<const float> preload_ao_v) {
  Impl& m = *impl_;
  if (!m.dev) return m.not_open("start");
  if (!m.plan) return {Errc::failed_precondition, m.label() + ": start before prepare()"};
  if (m.running) return {Errc::busy, m.label() + ": the stream already runs"};
  const std::size_t n_ao = m.plan->config.ao_channels.size();
  if (m.plan->ao_cmd && (preload_ao_v.empty() || preload_ao_v.size() % n_ao != 0))
    return {Errc::invalid_argument,
            fmt::format("{}: the preload must hold whole AO samples of {} channels (got {} values)",
                        m.label(), n_ao, preload_ao_v.size())};
  comedi_cmd ai = to_comedi(m.plan->ai_cmd);
  if (comedi_command(m.dev, &ai) < 0)
    return {Errc::unavailable,
            fmt::format("{}: AI command failed: {}", m.label(), comedi_error_text())};
  m.running = true;
  // Before the start only the AO buffer's worth fits; the rest goes once the stream runs.
  const bool ao = m.plan->ao_cmd.has_value();
  const auto head =
      preload_ao_v.first(ao ? std::min(preload_ao_v.size(), m.plan->buffers.preload_ao_values) : 0);
  const auto rest = ao ? preload_ao_v.subspan(head.size()) : std::span<const float>{};
  core::Status st;
  if (ao) {
    comedi_cmd cmd = to_comedi(*m.plan->ao_cmd);
    if (comedi_command(m.dev, &cmd) < 0)
      st = {Errc::unavailable,
            fmt::format("{}: AO command failed: {}", m.label(), comedi_error_text())};
    if (!st) st = m.encode_and_write(head, Clock::now() + std::chrono::seconds(1));
  }
  if (!st) st = m.trigger();
  if (!st && !rest.empty())
    st = write_ao(rest, comedi_timeout(rest.size() / n_ao * m.plan->config.ao_period_ns));
  if (st) stop();
  return st;
}

core::Status ComediDaq::write_ao(std::span<const float> ao_v, std::chrono::milliseconds timeout) {
  Impl& m = *impl_;
  if (!m.dev) return m.not_open("write_ao");
  if (!m.plan || !m.running)
    return {Errc::failed_precondition, m.label() + ": write_ao with no stream running"};
  const std::size_t n_ao = m.plan->config.ao_channels.size();
  if (n_ao == 0 || ao_v.size() % n_ao != 0)
    return {Errc::invalid_argument, fmt::format("{}: {} AO values are not whole samples of {} "
                                                "channels",
                                                m.label(), ao_v.size(), n_ao)};
  if (!m.plan->ao_cmd) return {};  // comedi_test: its AO never reaches AI; nothing to drive
  std::lock_guard lock(m.write_mu);
  return m.encode_and_write(ao_v, Clock::now() + timeout);
}

core::Status ComediDaq::read_ai(std::span<float> out, std::chrono::milliseconds timeout) {
  Impl& m = *impl_;
  if (!m.dev) return m.not_open("read_ai");
  if (!m.plan || !m.running)
    return {Errc::failed_precondition, m.label() + ": read_ai with no stream running"};
  const std::size_t n_ai = m.plan->config.ai_channels.size();
  if (out.size() % n_ai != 0)
    return {Errc::invalid_argument, fmt::format("{}: {} AI values are not whole scans of {} "
                                                "channels",
                                                m.label(), out.size(), n_ai)};
  std::lock_guard lock(m.read_mu);
  const auto deadline = Clock::now() + timeout;
  const std::size_t bytes = m.board.ai.sample_bytes();
  const std::size_t chunk = std::max<std::size_t>(n_ai, m.plan->buffers.read_chunk_values);
  for (std::size_t at = 0; at < out.size(); at += chunk) {
    const auto part = out.subspan(at, std::min(chunk, out.size() - at));
    m.read_buf.resize(part.size() * bytes);
    if (auto st = m.transfer(m.read_buf.data(), m.read_buf.size(), false, deadline)) return st;
    decode_comedi_samples(m.read_buf, m.ai_conv, bytes, part);
  }
  return {};
}

void ComediDaq::stop() {
  Impl& m = *impl_;
  if (!m.dev) return;
  comedi_cancel(m.dev, static_cast<unsigned>(m.board.ai.index));
  if (m.board.ao.index >= 0 && !m.board.is_comedi_test())
    comedi_cancel(m.dev, static_cast<unsigned>(m.board.ao.index));
  m.running = false;
}

core::Status ComediDaq::park(std::span<const float> ao_v) {
  Impl& m = *impl_;
  if (!m.dev) return m.not_open("park");
  const ComediSubdevice& ao = m.board.ao;
  if (ao.index < 0) return {Errc::not_found, m.label() + ": no analog output to park"};
  std::vector<int> channels;
  int range = -1;
  if (m.plan && m.plan->ao_range_index >= 0) {
    channels = m.plan->config.ao_channels;
    range = m.plan->ao_range_index;
  } else {
    for (std::size_t i = 0; i < ao_v.size(); ++i) channels.push_back(static_cast<int>(i));
    auto r = choose_comedi_range(ao.ranges, DaqStreamConfig{}.ao_range, m.label() + " AO");
    if (!r) return r.error();
    range = *r;
  }
  if (ao_v.size() != channels.size())
    return {Errc::invalid_argument, fmt::format("{}: park needs {} AO values, got {}", m.label(),
                                                channels.size(), ao_v.size())};
  const AnalogRangeV rv = ao.ranges[static_cast<std::size_t>(range)];
  for (std::size_t i = 0; i < channels.size(); ++i) {
    if (!(ao_v[i] >= rv.min_v && ao_v[i] <= rv.max_v))
      return {Errc::out_of_range, fmt::format("{}: park ao{} at {} V outside [{}, {}] V", m.label(),
                                              channels[i], ao_v[i], rv.min_v, rv.max_v)};
    const auto raw = m.converter(ao, channels[i], range).from_volts(ao_v[i]);
    if (comedi_data_write(m.dev, static_cast<unsigned>(ao.index),
                          static_cast<unsigned>(channels[i]), static_cast<unsigned>(range),
                          AREF_GROUND, raw) < 0)
      return {Errc::unavailable,
              fmt::format("{}: park ao{}: {}", m.label(), channels[i], comedi_error_text())};
  }
  return {};
}

std::unique_ptr<StreamingDaq> make_comedi_daq(std::string device_path) {
  return std::make_unique<ComediDaq>(std::move(device_path));
}

}  // namespace semservo::hw
