// The comedilib stand-in (see fake_comedilib.hpp): the calls hw::ComediDaq makes, on a model
// board behind a socket pair.
#include "fake_comedilib.hpp"

#include <fcntl.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>

namespace semservo::test {
namespace {
std::unique_ptr<FakeComedi> g_fake = std::make_unique<FakeComedi>();
}
FakeComedi& fake_comedi() { return *g_fake; }
void reset_fake_comedi() { g_fake = std::make_unique<FakeComedi>(); }
}  // namespace semservo::test

using semservo::test::fake_comedi;
using semservo::test::FakeComediSubdevice;

namespace {

constexpr unsigned kAi = 0, kAo = 1;
int g_errno = 0;

struct StoredCmd {
  comedi_cmd cmd{};
  std::vector<unsigned> chanlist;
  bool set = false;
};

const FakeComediSubdevice* sub_of(unsigned s) {
  return s == kAi ? &fake_comedi().ai : s == kAo ? &fake_comedi().ao : nullptr;
}

std::size_t bytes_of(unsigned s) { return (sub_of(s)->flags & SDF_LSAMPL) ? 4 : 2; }

double to_v(const FakeComediSubdevice& s, unsigned range, lsampl_t raw) {
  const comedi_range& r = s.ranges[range];
  return r.min + (r.max - r.min) * raw / s.maxdata;
}

lsampl_t from_v(const FakeComediSubdevice& s, unsigned range, double v) {
  const comedi_range& r = s.ranges[range];
  const double code = std::round((v - r.min) / (r.max - r.min) * s.maxdata);
  return static_cast<lsampl_t>(std::clamp(code, 0.0, double(s.maxdata)));
}

}  // namespace

struct comedi_t_struct {
  int fd = -1;    // the driver's end: read() = AI, write() = AO
  int peer = -1;  // the board's end
  StoredCmd ai, ao;
  std::thread worker;
  std::atomic<bool> cancel{false};

  bool wait(short events) {  // until the peer is ready or cancelled
    while (!cancel) {
      pollfd p{peer, events, 0};
      if (::poll(&p, 1, 10) > 0) return true;
    }
    return false;
  }
  bool put(const char* b, std::size_t n) {  // AI samples to the driver
    std::size_t done = 0;
    while (done < n) {
      if (!wait(POLLOUT)) return false;
      const ssize_t k = ::write(peer, b + done, n - done);
      if (k > 0) done += static_cast<std::size_t>(k);
      if (k == 0 || (k < 0 && errno != EAGAIN && errno != EINTR)) return false;
    }
    return true;
  }
  // Whole AO scans as they arrive (at least one, at most `max`), as raw codes.
  bool get_scans(std::vector<lsampl_t>& raw, unsigned n_ao, std::size_t max) {
    const std::size_t sz = bytes_of(kAo), scan = sz * n_ao;
    std::vector<char> buf(scan * max);
    std::size_t got = 0;
    while (got == 0 || got % scan != 0) {
      if (!wait(POLLIN)) return false;
      const ssize_t k = ::read(peer, buf.data() + got, (got == 0 ? buf.size() : scan - got % scan));
      if (k == 0 || (k < 0 && errno != EAGAIN && errno != EINTR)) return false;
      if (k > 0) got += static_cast<std::size_t>(k);
    }
    raw.resize(got / sz);
    for (std::size_t i = 0; i < raw.size(); ++i) {
      if (sz == 4) {
        std::memcpy(&raw[i], buf.data() + 4 * i, 4);
      } else {
        std::uint16_t h = 0;
        std::memcpy(&h, buf.data() + 2 * i, 2);
        raw[i] = h;
      }
    }
    return true;
  }
  void run();
  void stop_worker() {
    cancel = true;
    if (worker.joinable()) worker.join();
    cancel = false;
  }
  void fresh_pipe() {  // a cancelled command leaves no data behind
    int sv[2];
    ::socketpair(AF_UNIX, SOCK_STREAM, 0, sv);
    ::fcntl(sv[1], F_SETFL, O_NONBLOCK);
    if (fd >= 0) ::fcntl(sv[0], F_SETFL, ::fcntl(fd, F_GETFL));  // keep the driver's O_NONBLOCK
    if (fd < 0) {
      fd = sv[0];
    } else {
      ::dup2(sv[0], fd);
      ::close(sv[0]);
    }
    if (peer >= 0) ::close(peer);
    peer = sv[1];
  }
};

// AO scans in, ai_per_ao AI scans out for each; AI channel c loops AO channel c % n_ao back.
void comedi_t_struct::run() {
  if (fake_comedi().stuck) {
    while (!cancel) std::this_thread::sleep_for(std::chrono::milliseconds(5));
    return;
  }
  const comedi_cmd& a = ai.cmd;
  const unsigned n_ao = ao.set ? ao.cmd.chanlist_len : 0;
  const unsigned osr = ao.set ? ao.cmd.scan_begin_arg / a.scan_begin_arg : 1;
  const bool finite = a.stop_src == TRIG_COUNT;
  const std::size_t total = finite ? a.stop_arg / osr : SIZE_MAX;
  const std::size_t sz = bytes_of(kAi);
  std::vector<lsampl_t> raw;
  std::vector<char> out;
  for (std::size_t k = 0; !cancel && k < total;) {
    const std::size_t block = std::min<std::size_t>(1024, total - k);
    if (n_ao > 0 && !get_scans(raw, n_ao, block)) return;
    const std::size_t scans = n_ao > 0 ? raw.size() / n_ao : block;
    out.clear();
    for (std::size_t s = 0; s < scans; ++s, ++k) {
      for (unsigned i = 0; i < osr; ++i)
        for (unsigned c = 0; c < a.chanlist_len; ++c) {
          const double v = n_ao == 0 ? std::fmod(k * 0.001, 1.0)  // comedi_test: a sawtooth
                                     : to_v(fake_comedi().ao, CR_RANGE(ao.chanlist[c % n_ao]),
                                            raw[s * n_ao + c % n_ao]);
          const lsampl_t code = from_v(fake_comedi().ai, CR_RANGE(ai.chanlist[c]), v);
          const auto h = static_cast<std::uint16_t>(code);
          const char* p =
              sz == 4 ? reinterpret_cast<const char*>(&code) : reinterpret_cast<const char*>(&h);
          out.insert(out.end(), p, p + sz);
        }
    }
    if (!put(out.data(), out.size())) return;
  }
  if (finite && !cancel) ::shutdown(peer, SHUT_WR);  // the driver's read() then returns 0
}

namespace {

unsigned round_period(unsigned p, unsigned min, unsigned max) {
  const unsigned long long q = fake_comedi().quantum_ns;
  const unsigned long long r = (static_cast<unsigned long long>(p) + q / 2) / q * q;
  const unsigned long long lo = (min + q - 1) / q * q;  // the fastest whole tick
  return static_cast<unsigned>(std::clamp<unsigned long long>(r, lo, max));
}

// comedi's command_test: 1 bad source, 3 argument adjusted, 0 accepted unchanged.
int test_cmd(comedi_cmd* c) {
  const bool is_ai = c->subdev == kAi;
  const bool test_driver = fake_comedi().driver == "comedi_test";
  const unsigned starts = is_ai ? (test_driver ? TRIG_NOW : TRIG_INT | TRIG_NOW)
                                : (test_driver ? TRIG_INT : TRIG_INT | TRIG_EXT);
  if (!(c->start_src & starts) || c->scan_begin_src != TRIG_TIMER) return 1;
  const unsigned n = std::max(1u, c->chanlist_len);
  int rc = 0;
  auto adjust = [&rc](unsigned& field, unsigned value) {
    if (field != value) {
      field = value;
      rc = 3;
    }
  };
  const unsigned min = is_ai ? fake_comedi().ai_min_ns(n) : fake_comedi().ao_min_ns(n);
  adjust(c->scan_begin_arg, round_period(c->scan_begin_arg, min, fake_comedi().ao_max_ns));
  if (is_ai && c->convert_src == TRIG_TIMER && c->convert_arg < fake_comedi().ai_convert_min_ns)
    adjust(c->convert_arg, fake_comedi().ai_convert_min_ns);
  if (c->stop_src == TRIG_COUNT && c->stop_arg > fake_comedi().max_scans)
    adjust(c->stop_arg, fake_comedi().max_scans);
  return rc;
}

}  // namespace

extern "C" {

comedi_t* comedi_open(const char* path) {
  if (fake_comedi().denied_path == path) {
    errno = g_errno = EACCES;
    return nullptr;
  }
  if (fake_comedi().path != path) {
    errno = g_errno = ENOENT;
    return nullptr;
  }
  auto* dev = new comedi_t_struct;
  dev->fresh_pipe();
  return dev;
}

int comedi_close(comedi_t* dev) {
  dev->stop_worker();
  ::close(dev->fd);
  ::close(dev->peer);
  delete dev;
  return 0;
}

int comedi_errno(void) { return g_errno; }
const char* comedi_strerror(int e) { return std::strerror(e); }
int comedi_fileno(comedi_t* dev) { return dev->fd; }
const char* comedi_get_driver_name(comedi_t*) { return fake_comedi().driver.c_str(); }
const char* comedi_get_board_name(comedi_t*) { return fake_comedi().board.c_str(); }

int comedi_find_subdevice_by_type(comedi_t*, int type, unsigned start) {
  if (type == COMEDI_SUBD_AI && start <= kAi) return kAi;
  if (type == COMEDI_SUBD_AO && start <= kAo) return kAo;
  return -1;
}
int comedi_get_read_subdevice(comedi_t*) { return kAi; }
int comedi_get_write_subdevice(comedi_t*) { return kAo; }
int comedi_set_read_subdevice(comedi_t*, unsigned) { return -1; }
int comedi_set_write_subdevice(comedi_t*, unsigned) { return -1; }
int comedi_get_n_channels(comedi_t*, unsigned s) { return sub_of(s)->n_channels; }
lsampl_t comedi_get_maxdata(comedi_t*, unsigned s, unsigned) { return sub_of(s)->maxdata; }
int comedi_get_subdevice_flags(comedi_t*, unsigned s) { return sub_of(s)->flags; }
int comedi_get_n_ranges(comedi_t*, unsigned s, unsigned) {
  return static_cast<int>(sub_of(s)->ranges.size());
}
comedi_range* comedi_get_range(comedi_t*, unsigned s, unsigned, unsigned r) {
  return const_cast<comedi_range*>(&sub_of(s)->ranges.at(r));
}
int comedi_get_buffer_size(comedi_t*, unsigned s) { return sub_of(s)->buffer_bytes; }

int comedi_get_cmd_generic_timed(comedi_t*, unsigned s, comedi_cmd* c, unsigned n, unsigned ns) {
  const FakeComediSubdevice* sub = sub_of(s);
  if (!sub || n < 1 || static_cast<int>(n) > sub->n_channels) return -1;
  *c = comedi_cmd{};
  c->subdev = s;
  c->start_src = s == kAi && fake_comedi().driver == "comedi_test" ? TRIG_NOW : TRIG_INT;
  c->scan_begin_src = TRIG_TIMER;
  c->scan_begin_arg = ns;
  c->convert_src = s == kAi ? TRIG_TIMER : TRIG_NOW;
  c->convert_arg = s == kAi ? ns / n : 0;
  c->scan_end_src = TRIG_COUNT;
  c->scan_end_arg = n;
  c->stop_src = TRIG_COUNT;
  c->stop_arg = 2;
  c->chanlist_len = n;
  test_cmd(c);
  return test_cmd(c) == 0 ? 0 : -1;
}

int comedi_command_test(comedi_t*, comedi_cmd* c) { return test_cmd(c); }

int comedi_command(comedi_t* dev, comedi_cmd* c) {
  StoredCmd& slot = c->subdev == kAi ? dev->ai : dev->ao;
  comedi_cmd probe = *c;
  if (slot.set || test_cmd(&probe) != 0) {
    errno = g_errno = slot.set ? EBUSY : EINVAL;
    return -1;
  }
  slot.cmd = *c;
  slot.chanlist.assign(c->chanlist, c->chanlist + c->chanlist_len);
  slot.set = true;
  fake_comedi().record(c->subdev == kAi ? "command ai" : "command ao");
  if (c->subdev == kAi && c->start_src == TRIG_NOW)
    dev->worker = std::thread([dev] { dev->run(); });
  return 0;
}

int comedi_internal_trigger(comedi_t* dev, unsigned s, unsigned trignum) {
  const bool ok = s == kAi ? dev->ai.set && trignum == 0
                           : dev->ao.set && fake_comedi().ao_trignums.count(trignum) > 0;
  fake_comedi().record(std::string("trigger ") + (s == kAi ? "ai " : "ao ") +
                       std::to_string(trignum) + (ok ? "" : " refused"));
  if (!ok) {
    errno = g_errno = EINVAL;
    return -1;
  }
  if (s == kAi) dev->worker = std::thread([dev] { dev->run(); });
  return 1;
}

int comedi_cancel(comedi_t* dev, unsigned s) {
  fake_comedi().record(s == kAi ? "cancel ai" : "cancel ao");
  dev->stop_worker();
  (s == kAi ? dev->ai : dev->ao).set = false;
  if (!dev->ai.set && !dev->ao.set) dev->fresh_pipe();
  return 0;
}

int comedi_data_write(comedi_t*, unsigned s, unsigned ch, unsigned r, unsigned aref, lsampl_t v) {
  fake_comedi().record("data_write " + std::to_string(s) + " " + std::to_string(ch) + " " +
                       std::to_string(r) + " " + std::to_string(aref) + " " + std::to_string(v));
  return 1;
}

char* comedi_get_default_calibration_path(comedi_t*) { return nullptr; }
comedi_calibration_t* comedi_parse_calibration_file(const char*) { return nullptr; }
void comedi_cleanup_calibration(comedi_calibration_t*) {}
int comedi_get_softcal_converter(unsigned, unsigned, unsigned, enum comedi_conversion_direction,
                                 const comedi_calibration_t*, comedi_polynomial_t*) {
  return -1;
}

}  // extern "C"
