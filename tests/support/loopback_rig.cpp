#include "semservo_test/loopback_rig.hpp"

#include <arpa/inet.h>
#include <ifaddrs.h>
#include <net/if.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>

#include <thread>

#include <boost/asio/connect.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/write.hpp>
#include <catch2/catch.hpp>

#include "semservo/net/server.hpp"
#include "semservo/tasks/service.hpp"

namespace semservo::test {
namespace asio = boost::asio;

LoopbackRig::LoopbackRig(RigOptions o) : o_(o) {
  start_image_server();
  start_control_server();
  // Ready when frames flow all the way to the control server.
  REQUIRE(eventually(
      [&] { return control_->link().connected() && control_->link().latest() != nullptr; }));
}

LoopbackRig::~LoopbackRig() {
  stop_control_server();
  stop_image_server();
}

void LoopbackRig::start_image_server() {
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", image_port_};
  io.session.frame_queue_depth = o_.image_queue_depth;
  io.backend.kind = o_.backend;
  io.backend.bit_depth = o_.bit_depth;
  io.initial_params = {{"width", o_.width}, {"height", o_.height}, {"dwell_ns", o_.dwell_ns}};
  io.shutdown_deadline = std::chrono::milliseconds(500);
  auto be = image_server::make_backend(io.backend);
  image_ = std::make_unique<image_server::ImageServer>(io, std::move(be));
  // A restarted server binds its old port again; retry briefly in case the kernel lags.
  for (int i = 0; i < 50; ++i) {
    auto p = image_->start();
    if (p) {
      image_port_ = *p;
      return;
    }
    image_ =
        std::make_unique<image_server::ImageServer>(io, image_server::make_backend(io.backend));
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  FAIL("image server did not start");
}

void LoopbackRig::stop_image_server() {
  if (image_) image_->stop();
  image_.reset();
}

void LoopbackRig::start_control_server() {
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", image_port_};
  co.link.backoff_initial = o_.backoff_initial;
  co.link.backoff_max = o_.backoff_max;
  co.link.connect_timeout = std::chrono::milliseconds(500);
  co.session.frame_queue_depth = o_.control_queue_depth;
  co.session.socket_send_buffer_bytes = o_.control_send_buffer_bytes;
  co.shutdown_deadline = std::chrono::milliseconds(500);
  control_ = std::make_unique<control_server::ControlServer>(co, tasks::make_task_service);
  auto p = control_->start();
  REQUIRE(p.ok());
  control_port_ = *p;
}

void LoopbackRig::stop_control_server() {
  if (control_) control_->stop();
  control_.reset();
}

std::unique_ptr<client::Client> LoopbackRig::client(client::ClientOptions o) {
  auto c = std::make_unique<client::Client>(o);
  auto st = c->connect("127.0.0.1", control_port_);
  INFO(st.message());
  REQUIRE_FALSE(st);
  return c;
}

bool LoopbackRig::eventually(const std::function<bool()>& pred, std::chrono::milliseconds timeout) {
  const auto until = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < until) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  return pred();
}

struct RawSocket::Impl {
  asio::io_context io;
  asio::ip::tcp::socket sock{io};
  net::FrameDecoder dec;
};

RawSocket::RawSocket(std::uint16_t port) : impl_(std::make_unique<Impl>()) {
  impl_->sock.connect({asio::ip::make_address("127.0.0.1"), port});
}

RawSocket::RawSocket(std::uint16_t port, const std::string& source_address)
    : impl_(std::make_unique<Impl>()) {
  impl_->sock.open(asio::ip::tcp::v4());
  impl_->sock.bind({asio::ip::make_address(source_address), 0});
  impl_->sock.connect({asio::ip::make_address("127.0.0.1"), port});
}

std::optional<std::string> own_non_loopback_address() {
  ifaddrs* list = nullptr;
  if (::getifaddrs(&list) != 0) return std::nullopt;
  std::optional<std::string> out;
  for (ifaddrs* i = list; i != nullptr && !out; i = i->ifa_next) {
    if (i->ifa_addr == nullptr || i->ifa_addr->sa_family != AF_INET) continue;
    if ((i->ifa_flags & IFF_UP) == 0 || (i->ifa_flags & IFF_LOOPBACK) != 0) continue;
    char text[INET_ADDRSTRLEN] = {};
    const auto* sin = reinterpret_cast<const sockaddr_in*>(i->ifa_addr);
    if (::inet_ntop(AF_INET, &sin->sin_addr, text, sizeof text) == nullptr) continue;
    if (!asio::ip::make_address_v4(text).is_loopback()) out = text;
  }
  ::freeifaddrs(list);
  return out;
}

RawSocket::~RawSocket() = default;

void RawSocket::write(const std::string& bytes) {
  boost::system::error_code ec;
  asio::write(impl_->sock, asio::buffer(bytes), ec);
}

void RawSocket::send(const net::Envelope& env) {
  auto w = net::encode(env);
  REQUIRE(w.ok());
  write((*w)->flatten());
}

namespace {
/// Waits until the socket is readable; false on timeout.
bool readable(int fd, std::chrono::milliseconds timeout) {
  pollfd p{fd, POLLIN, 0};
  return ::poll(&p, 1, static_cast<int>(timeout.count())) > 0;
}
}  // namespace

std::optional<net::Envelope> RawSocket::receive(std::chrono::milliseconds timeout) {
  const auto until = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    auto r = impl_->dec.next();
    if (!r) return std::nullopt;
    if (*r) {
      if ((*r)->body_case() == net::Envelope::kHeartbeat) continue;
      return std::move(**r);
    }
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
        until - std::chrono::steady_clock::now());
    if (left.count() <= 0 || !readable(impl_->sock.native_handle(), left)) return std::nullopt;
    char buf[65536];
    boost::system::error_code ec;
    const std::size_t n = impl_->sock.read_some(asio::buffer(buf), ec);
    if (ec) return std::nullopt;
    impl_->dec.feed(buf, n);
  }
}

bool RawSocket::closed_by_peer(std::chrono::milliseconds timeout) {
  const auto until = std::chrono::steady_clock::now() + timeout;
  for (;;) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
        until - std::chrono::steady_clock::now());
    if (left.count() <= 0 || !readable(impl_->sock.native_handle(), left)) return false;
    char buf[65536];
    boost::system::error_code ec;
    impl_->sock.read_some(asio::buffer(buf), ec);
    if (ec) return true;  // EOF or reset
  }
}

std::optional<net::Envelope> RawSocket::hello() {
  net::Envelope h;
  h.set_request_id(1);
  h.mutable_hello()->set_protocol_version(net::kProtocolVersion);
  h.mutable_hello()->set_min_protocol_version(net::kMinProtocolVersion);
  h.mutable_hello()->set_software("raw test socket");
  send(h);
  return receive();
}

}  // namespace semservo::test
