#include <catch2/catch.hpp>

#include <atomic>
#include <future>
#include <thread>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>

#include "semservo/net/connection.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/server.hpp"
#include "semservo_test/loopback_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
using net::Envelope;
using test::RawSocket;

namespace {
/// Echoes every request back as an OK Status carrying the body name; "subscribe" subscribes.
class EchoService : public net::Service {
 public:
  void on_message(const net::SessionPtr& s, Envelope&& env) override {
    ++messages;
    if (env.body_case() == Envelope::kSubscribe) {
      s->subscription().active = true;
      s->set_frame_queue_depth(env.subscribe().queue_depth());
    }
    s->send(net::make_status(v1::OK, net::body_name(env), env.request_id()));
  }
  void on_closed(const net::SessionPtr&, const core::Error&) override { ++closed; }
  std::atomic<int> messages{0}, closed{0};
};

struct ServerRig {
  explicit ServerRig(net::SessionOptions so = {}) {
    net::ServerOptions o;
    o.session = so;
    o.max_sessions = 8;
    server = std::make_unique<net::Server>(io.get_executor(), o, service);
    auto p = server->listen();
    REQUIRE(p.ok());
    port = *p;
    server->start();
    thread = std::thread([this] { io.run(); });
  }
  ~ServerRig() {
    server->stop(200ms);
    std::this_thread::sleep_for(50ms);
    guard.reset();
    io.stop();
    thread.join();
  }
  boost::asio::io_context io;
  boost::asio::executor_work_guard<boost::asio::io_context::executor_type> guard{io.get_executor()};
  EchoService service;
  std::unique_ptr<net::Server> server;
  std::uint16_t port = 0;
  std::thread thread;
};

/// Runs Connection::connect on `io` and hands the result to `done`.
void spawn_connect(boost::asio::io_context& io, net::ConnectOptions co,
                   std::function<void(core::Result<net::ConnectionPtr>)> done) {
  boost::asio::co_spawn(
      io,
      [&io, co, done]() -> boost::asio::awaitable<void> {
        done(co_await net::Connection::connect(io.get_executor(), co, nullptr, nullptr));
      },
      boost::asio::detached);
}

Envelope request(std::uint64_t id) {
  Envelope e;
  e.set_request_id(id);
  e.mutable_status_request();
  return e;
}
}  // namespace

TEST_CASE("handshake: hello first, then requests are served", "[unit][net]") {
  ServerRig rig;
  RawSocket s(rig.port);
  auto h = s.hello();
  REQUIRE(h);
  REQUIRE(h->body_case() == Envelope::kHello);
  CHECK(h->request_id() == 1);
  CHECK(h->hello().protocol_version() == net::kProtocolVersion);
  CHECK(h->hello().auth_challenge().empty());
  s.send(request(2));
  auto r = s.receive();
  REQUIRE(r);
  CHECK(r->request_id() == 2);
  CHECK(r->status().reason() == "status_request");
}

TEST_CASE("a request before hello is refused and the connection closed", "[unit][net]") {
  ServerRig rig;
  RawSocket s(rig.port);
  s.send(request(9));
  auto r = s.receive();
  REQUIRE(r);
  CHECK(r->status().code() == v1::FAILED_PRECONDITION);
  CHECK_THAT(r->status().reason(), Catch::Contains("hello"));
  CHECK(s.closed_by_peer());
}

TEST_CASE("incompatible protocol versions are refused with both ranges", "[unit][net]") {
  ServerRig rig;
  RawSocket s(rig.port);
  Envelope h;
  h.mutable_hello()->set_protocol_version(9);
  h.mutable_hello()->set_min_protocol_version(7);
  s.send(h);
  auto r = s.receive();
  REQUIRE(r);
  CHECK(r->status().code() == v1::FAILED_PRECONDITION);
  CHECK_THAT(r->status().reason(), Catch::Contains("7..9"));
}

TEST_CASE("a request written one byte at a time is answered", "[unit][net]") {
  ServerRig rig;
  RawSocket s(rig.port);
  REQUIRE(s.hello());
  auto w = net::encode(request(5));
  const std::string bytes = (*w)->flatten();
  for (char c : bytes) {
    s.write(std::string(1, c));
    std::this_thread::sleep_for(1ms);
  }
  auto r = s.receive();
  REQUIRE(r);
  CHECK(r->request_id() == 5);
}

TEST_CASE("oversized, unparsable and truncated input closes only that connection", "[unit][net]") {
  net::SessionOptions so;
  so.max_message_bytes = 4096;
  ServerRig rig(so);
  RawSocket bystander(rig.port);
  REQUIRE(bystander.hello());

  SECTION("oversized length") {
    RawSocket bad(rig.port);
    REQUIRE(bad.hello());
    std::string p(4, '\0');
    net::put_length_prefix(1u << 30, p.data());
    bad.write(p);
    auto r = bad.receive();
    REQUIRE(r);
    CHECK(r->status().code() == v1::PROTOCOL_ERROR);
    CHECK_THAT(r->status().reason(), Catch::Contains("exceeds the limit of 4096"));
    CHECK(bad.closed_by_peer());
  }
  SECTION("unparsable body") {
    RawSocket bad(rig.port);
    REQUIRE(bad.hello());
    std::string p(4, '\0');
    net::put_length_prefix(8, p.data());
    bad.write(p + std::string(8, '\xff'));
    auto r = bad.receive();
    REQUIRE(r);
    CHECK(r->status().code() == v1::PROTOCOL_ERROR);
    CHECK(bad.closed_by_peer());
  }
  SECTION("truncated message, then the peer goes away") {
    {
      RawSocket bad(rig.port);
      REQUIRE(bad.hello());
      auto w = net::encode(request(3));
      bad.write((*w)->flatten().substr(0, 5));
    }
    REQUIRE(test::LoopbackRig::eventually([&] { return rig.service.closed.load() >= 1; }));
  }
  SECTION("garbage instead of a hello") {
    RawSocket bad(rig.port);
    bad.write("GET / HTTP/1.1\r\nHost: x\r\n\r\n");
    CHECK(bad.closed_by_peer());
  }
  // The other connection is untouched.
  bystander.send(request(77));
  auto r = bystander.receive();
  REQUIRE(r);
  CHECK(r->request_id() == 77);
}

TEST_CASE("a silent peer is closed after the idle timeout, heartbeats keep a link alive",
          "[unit][net]") {
  net::SessionOptions so;
  so.idle_timeout = 300ms;
  so.heartbeat_interval = 50ms;
  ServerRig rig(so);
  RawSocket silent(rig.port);
  REQUIRE(silent.hello());
  const auto t0 = std::chrono::steady_clock::now();
  CHECK(silent.closed_by_peer(3000ms));
  CHECK(std::chrono::steady_clock::now() - t0 < 2000ms);

  // A Connection sends heartbeats on its own, so it outlives several idle timeouts.
  boost::asio::io_context io;
  auto guard = boost::asio::make_work_guard(io);
  std::thread t([&] { io.run(); });
  net::ConnectOptions co;
  co.server = {"127.0.0.1", rig.port};
  co.session.heartbeat_interval = 50ms;
  std::promise<core::Result<net::ConnectionPtr>> p;
  spawn_connect(io, co, [&](core::Result<net::ConnectionPtr> r) { p.set_value(std::move(r)); });
  auto c = p.get_future().get();
  REQUIRE(c.ok());
  std::this_thread::sleep_for(1000ms);
  CHECK_FALSE((*c)->closed());
  (*c)->close();
  guard.reset();
  t.join();
}

TEST_CASE(
    "releasing a connection without close() closes its link, and nothing outlives the io_context",
    "[unit][net]") {
  ServerRig rig;
  net::ConnectOptions co;
  co.server = {"127.0.0.1", rig.port};
  co.session.heartbeat_interval = 50ms;
  const auto connect_on = [&](boost::asio::io_context& io) {
    std::promise<core::Result<net::ConnectionPtr>> p;
    spawn_connect(io, co, [&](core::Result<net::ConnectionPtr> r) { p.set_value(std::move(r)); });
    auto r = p.get_future().get();
    REQUIRE(r.ok());
    return *r;
  };

  // The last handle goes: the server sees the link close (heartbeats would keep it open).
  {
    boost::asio::io_context io;
    auto guard = boost::asio::make_work_guard(io);
    std::thread t([&] { io.run(); });
    auto c = connect_on(io);
    std::weak_ptr<net::Connection> weak = c;
    c.reset();
    CHECK(test::LoopbackRig::eventually([&] { return weak.expired(); }, 3000ms));
    CHECK(test::LoopbackRig::eventually([&] { return rig.service.closed.load() == 1; }, 3000ms));
    io.stop();  // not run-to-completion: an open link would keep io.run() going
    t.join();
  }

  // The network thread stops first, so no close ever runs: destroying the io_context still
  // frees the session (the session and its connection used to keep each other alive for good).
  std::weak_ptr<net::Session> session;
  {
    auto io = std::make_unique<boost::asio::io_context>();
    auto guard = boost::asio::make_work_guard(*io);
    std::thread t([&] { io->run(); });
    auto c = connect_on(*io);
    session = c->session().shared_from_this();
    io->stop();
    t.join();
    c.reset();
    CHECK_FALSE(session.expired());  // its coroutines are still parked in the io_context
    guard.reset();
    io.reset();
  }
  CHECK(session.expired());
}

TEST_CASE("connecting to a closed port names the server and the reason", "[unit][net]") {
  std::uint16_t port = 0;
  {
    ServerRig rig;
    port = rig.port;
  }
  boost::asio::io_context io;
  net::ConnectOptions co;
  co.server = {"127.0.0.1", port};
  co.server_kind = "control server";
  std::optional<core::Result<net::ConnectionPtr>> out;
  spawn_connect(io, co, [&](core::Result<net::ConnectionPtr> r) { out = std::move(r); });
  io.run();
  REQUIRE(out);
  REQUIRE_FALSE(out->ok());
  CHECK(out->error().message() == "cannot reach control server at 127.0.0.1:" +
                                      std::to_string(port) + ": connection refused");
}

TEST_CASE(
    "a subscriber that does not read loses the oldest frames, counted, within its queue bound",
    "[unit][net]") {
  ServerRig rig;
  RawSocket s(rig.port);
  REQUIRE(s.hello());
  Envelope sub;
  sub.set_request_id(2);
  sub.mutable_subscribe()->set_queue_depth(3);
  s.send(sub);
  REQUIRE(s.receive());
  // 1 MiB frames: the socket buffers fill after a few, then the session queue drops the oldest.
  auto f = std::make_shared<core::Frame>();
  f->header.width = 1024;
  f->header.height = 1024;
  f->header.bit_depth = 8;
  f->image = cv::Mat(1024, 1024, CV_8UC1, cv::Scalar(7));
  const int n = 200;
  for (int i = 1; i <= n; ++i) {
    auto copy = std::make_shared<core::Frame>(*f);
    copy->header.sequence = static_cast<std::uint64_t>(i);
    rig.server->publish_frame(*net::encode_frame(copy));
  }
  REQUIRE(test::LoopbackRig::eventually([&] { return rig.server->frames_dropped() > 0; }));
  std::this_thread::sleep_for(100ms);
  const auto dropped = rig.server->frames_dropped();
  // Now read everything that is left: sequences increase, and the last one is the newest.
  std::uint64_t last = 0, got = 0;
  while (auto e = s.receive(500ms)) {
    if (e->body_case() != Envelope::kFrame) continue;
    CHECK(e->frame().header().sequence() > last);
    last = e->frame().header().sequence();
    ++got;
  }
  CHECK(last == n);
  CHECK(got + dropped == n);
  CHECK(got < n);
}

TEST_CASE("loopback means 127.0.0.0/8 and ::1, also IPv4-mapped", "[unit][net]") {
  using boost::asio::ip::make_address;
  for (const char* a : {"127.0.0.1", "127.5.6.7", "::1", "::ffff:127.0.0.1"}) {
    CAPTURE(a);
    CHECK(net::is_loopback(make_address(a)));
  }
  for (const char* a :
       {"0.0.0.0", "::", "192.0.2.7", "10.1.2.3", "::ffff:10.1.2.3", "fd00::2", "128.0.0.1"}) {
    CAPTURE(a);
    CHECK_FALSE(net::is_loopback(make_address(a)));
  }
}

TEST_CASE("a server without an authenticator listens on loopback only, unless told it is insecure",
          "[unit][net]") {
  boost::asio::io_context io;
  EchoService service;
  for (const char* host : {"0.0.0.0", "::"}) {
    CAPTURE(host);
    net::ServerOptions o;
    o.listen = {host, 0};
    net::Server refused(io.get_executor(), o, service);
    auto p = refused.listen();
    REQUIRE_FALSE(p);
    CHECK_THAT(p.error().message(),
               Catch::Contains("without authentication") && Catch::Contains("--insecure-no-auth"));
  }
  net::ServerOptions o;
  o.listen = {"0.0.0.0", 0};
  o.insecure_no_auth = true;
  net::Server insecure(io.get_executor(), o, service);
  CHECK(insecure.listen());
  o.listen = {"localhost", 0};
  o.insecure_no_auth = false;
  net::Server local(io.get_executor(), o, service);
  CHECK(local.listen());
}
