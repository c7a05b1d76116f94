#pragma once
/// Helpers of the daemon and framing fuzz targets: a blocking loopback client that speaks the
/// wire framing with poll() deadlines, and the input layout used by the daemon targets.
#include <arpa/inet.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "fuzz_common.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/framing.hpp"

namespace semservo::fuzz {

/// A blocking TCP client on 127.0.0.1 with explicit deadlines on every read.
class RawClient {
 public:
  /// Connects, retrying for up to 5 s: libFuzzer's SIGALRM (its -timeout watchdog, installed
  /// without SA_RESTART) can interrupt a connect() that is waiting for the loopback handshake on
  /// a loaded machine, which is not the daemon's fault. A daemon that stays unreachable is.
  explicit RawClient(std::uint16_t port) {
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(port);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(5);
    for (;;) {
      fd_ = ::socket(AF_INET, SOCK_STREAM, 0);
      if (fd_ < 0) fail(std::string("socket() failed: ") + std::strerror(errno));
      if (::connect(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0) break;
      const int err = errno;
      ::close(fd_);
      if (std::chrono::steady_clock::now() >= until)
        fail("cannot connect to the daemon on port " + std::to_string(port) +
             " for 5 s: " + std::strerror(err));
      ::usleep(20000);
    }
    int one = 1;
    ::setsockopt(fd_, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  }
  ~RawClient() { ::close(fd_); }
  /// Half-closes: the daemon sees end of stream.
  void shutdown_write() { ::shutdown(fd_, SHUT_WR); }
  RawClient(const RawClient&) = delete;
  RawClient& operator=(const RawClient&) = delete;

  /// Writes everything; false when the peer closed (EPIPE/ECONNRESET), which is a legal outcome.
  bool write_all(std::string_view bytes) {
    while (!bytes.empty()) {
      ssize_t n = ::send(fd_, bytes.data(), bytes.size(), MSG_NOSIGNAL);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) return false;
      bytes.remove_prefix(static_cast<std::size_t>(n));
    }
    return true;
  }
  bool send(const net::Envelope& env) {
    std::string body;
    env.SerializeToString(&body);
    return send_body(body);
  }
  bool send_body(std::string_view body) {
    std::string w(4, '\0');
    net::put_length_prefix(static_cast<std::uint32_t>(body.size()), w.data());
    w.append(body);
    return write_all(w);
  }

  enum class Got { message, closed, timeout, bad_stream };
  /// Reads the next message within `deadline`.
  Got next(net::Envelope& out, std::chrono::steady_clock::time_point deadline) {
    for (;;) {
      auto r = dec_.next();
      if (!r) return Got::bad_stream;
      if (r->has_value()) {
        out = std::move(**r);
        return Got::message;
      }
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
          deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) return Got::timeout;
      pollfd p{fd_, POLLIN, 0};
      int pr = ::poll(&p, 1, static_cast<int>(left.count()));
      if (pr == 0) return Got::timeout;
      if (pr < 0) continue;
      char buf[65536];
      ssize_t n = ::recv(fd_, buf, sizeof buf, 0);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) return Got::closed;
      dec_.feed(buf, static_cast<std::size_t>(n));
    }
  }

 private:
  int fd_ = -1;
  net::FrameDecoder dec_{256u << 20};
};

/// Stops the in-process daemons before the process tears down its statics. libFuzzer ends a
/// run with exit() from the main thread; daemon threads still running then read objects that
/// static destructors are freeing (spdlog's registry, the simulator's tables): a
/// heap-use-after-free. Call once the daemons are up: atexit handlers and static destructors run
/// in reverse order of registration, so whatever was constructed before this call outlives
/// `stop` (objects first built later must not need destroying; see sim::SmallPoisson).
inline void stop_at_exit(void (*stop)()) {
  if (std::atexit(stop) != 0) fail("cannot register the daemons' stop at exit");
}

/// Input layout of the daemon targets. Byte 0 bit 0: raw mode (the rest goes to the socket as
/// is, from the very first byte, handshake included). Otherwise the client says hello and the
/// rest is a list of chunks `[u16 little-endian n][n bytes]`, each sent as one framed message
/// body (whether or not it parses as an Envelope).
struct DaemonInput {
  bool raw = false;
  std::string_view raw_bytes;
  std::vector<std::string_view> bodies;
};

inline DaemonInput split_input(const std::uint8_t* data, std::size_t size) {
  DaemonInput in;
  if (size == 0) return in;
  in.raw = data[0] & 1;
  const char* p = reinterpret_cast<const char*>(data + 1);
  std::size_t n = size - 1;
  if (in.raw) {
    in.raw_bytes = {p, n};
    return in;
  }
  while (n >= 2) {
    std::size_t len = static_cast<std::uint8_t>(p[0]) |
                      (static_cast<std::size_t>(static_cast<std::uint8_t>(p[1])) << 8);
    p += 2;
    n -= 2;
    len = std::min(len, n);
    in.bodies.emplace_back(p, len);
    p += len;
    n -= len;
  }
  return in;
}

/// The input of a daemon target without `set` requests for width or height above 256 px: large
/// frames only slow the fuzzer down, they do not make the daemon wrong.
inline DaemonInput daemon_input(const std::uint8_t* data, std::size_t size) {
  auto in = split_input(data, size);
  std::erase_if(in.bodies, [](std::string_view body) {
    net::Envelope e;
    if (!e.ParseFromArray(body.data(), static_cast<int>(body.size()))) return false;
    if (e.body_case() != net::Envelope::kSetParam) return false;
    const auto& n = e.set_param().name();
    if (n != "width" && n != "height") return false;
    auto d = net::numeric_value(e.set_param().value(), n);
    return d && !(*d <= 256.0);
  });
  return in;
}

/// Encodes chunks in the DaemonInput layout (seed corpora).
inline std::string join_bodies(const std::vector<net::Envelope>& envs) {
  std::string out(1, '\0');
  for (const auto& e : envs) {
    std::string b;
    e.SerializeToString(&b);
    out.push_back(static_cast<char>(b.size() & 0xff));
    out.push_back(static_cast<char>((b.size() >> 8) & 0xff));
    out += b;
  }
  return out;
}

/// Request id of the sentinel status request that ends every exchange.
inline constexpr std::uint64_t kSentinelId = 0x5e57'1ce1'0000'0001ull;

/// Sends `in` to the daemon on `port`, then a StatusRequest, and requires that the daemon either
/// answers the sentinel or closes the connection within `budget` (never hangs).
inline void exchange(std::uint16_t port, const DaemonInput& in, std::chrono::milliseconds budget) {
  RawClient c(port);
  bool open = true;
  if (in.raw) {
    // Raw bytes, then end of stream: the daemon must close the connection within the budget
    // (whatever it made of the bytes, a truncated tail included).
    c.write_all(in.raw_bytes);
    c.shutdown_write();
    open = false;
  } else {
    net::Envelope hello;
    hello.mutable_hello()->set_protocol_version(1);
    hello.mutable_hello()->set_min_protocol_version(1);
    hello.mutable_hello()->set_software("semservo-fuzz");
    hello.mutable_hello()->set_peer_kind("client");
    open = c.send(hello);
    for (auto b : in.bodies) {
      if (!open) break;
      open = c.send_body(b);
    }
  }
  if (open) {
    net::Envelope st;
    st.set_request_id(kSentinelId);
    st.mutable_status_request();
    open = c.send(st);
  }
  const auto deadline = std::chrono::steady_clock::now() + budget;
  net::Envelope m;
  for (;;) {
    auto g = c.next(m, deadline);
    if (g == RawClient::Got::closed) return;
    if (g == RawClient::Got::bad_stream) fail("the daemon sent bytes that do not decode");
    if (g == RawClient::Got::timeout) {
      fail(
          in.raw
              ? "the daemon did not close a connection whose peer ended the stream"
              : "the daemon neither answered the status request nor closed the connection in time");
    }
    if (m.request_id() == kSentinelId) return;
  }
}

}  // namespace semservo::fuzz
