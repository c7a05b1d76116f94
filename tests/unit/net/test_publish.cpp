#include <catch2/catch.hpp>

#include <future>
#include <thread>

#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/post.hpp>

#include "semservo/net/convert.hpp"
#include "semservo/net/framing.hpp"
#include "semservo/net/server.hpp"
#include "semservo_test/loopback_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
using net::Envelope;
using test::RawSocket;

namespace {
/// Subscribes a session when asked; answers everything with OK.
class SubscribeService : public net::Service {
 public:
  void on_message(const net::SessionPtr& s, Envelope&& env) override {
    if (env.body_case() == Envelope::kSubscribe) {
      s->subscription().active = true;
      s->set_frame_queue_depth(env.subscribe().queue_depth());
    }
    s->send(net::make_status(v1::OK, net::body_name(env), env.request_id()));
  }
};

net::WirePtr frame_wire(std::uint64_t seq) {
  auto f = std::make_shared<core::Frame>();
  f->image = cv::Mat(16, 16, CV_8UC1, cv::Scalar(seq % 256));
  f->header.width = 16;
  f->header.height = 16;
  f->header.bit_depth = 8;
  f->header.sequence = seq;
  auto w = net::encode_frame(core::FramePtr(std::move(f)));
  REQUIRE(w.ok());
  return *w;
}
}  // namespace

TEST_CASE(
    "frames published to a stalled network thread wait in a bounded hand-off that keeps the newest",
    "[unit][net]") {
  boost::asio::io_context io;
  auto guard = boost::asio::make_work_guard(io);
  SubscribeService service;
  net::ServerOptions o;
  auto server = std::make_unique<net::Server>(io.get_executor(), o, service);
  auto port = server->listen();
  REQUIRE(port.ok());
  server->start();
  std::thread thread([&] { io.run(); });

  RawSocket s(*port);
  REQUIRE(s.hello());
  Envelope sub;
  sub.set_request_id(2);
  sub.mutable_subscribe()->set_queue_depth(4);
  s.send(sub);
  auto ok = s.receive();
  REQUIRE(ok);
  REQUIRE(ok->status().code() == v1::OK);

  // Stall the network thread, then publish 100 frames from this thread.
  std::promise<void> release;
  std::promise<void> stalled;
  boost::asio::post(io, [&] {
    stalled.set_value();
    release.get_future().wait();
  });
  stalled.get_future().wait();
  const std::uint64_t dropped_before = server->frames_dropped();
  for (std::uint64_t i = 1; i <= 100; ++i) server->publish_frame(frame_wire(i));
  // Only kMaxPublishedWaiting frames wait for the stalled strand, the newest; the older ones are
  // dropped and counted.
  const auto waiting = net::Session::kMaxPublishedWaiting;
  CHECK(server->frames_dropped() - dropped_before == 100 - waiting);
  release.set_value();

  // Once the thread runs again the waiting frames go through the queue of 4: the newest 4 arrive.
  std::uint64_t last = 0;
  for (int k = 0; k < 4; ++k) {
    auto e = s.receive();
    REQUIRE(e);
    REQUIRE(e->body_case() == Envelope::kFrame);
    CHECK(e->frame().header().sequence() == 97 + static_cast<std::uint64_t>(k));
    last = e->frame().header().sequence();
  }
  CHECK(last == 100);
  CHECK(server->frames_dropped() - dropped_before == 96);
  // And the session takes new frames again.
  server->publish_frame(frame_wire(500));
  auto e = s.receive();
  REQUIRE(e);
  CHECK(e->frame().header().sequence() == 500);

  server->stop(200ms);
  guard.reset();
  io.stop();
  thread.join();
}

TEST_CASE(
    "frames waiting for a stalled network thread are bounded in bytes too, keeping the newest",
    "[unit][net]") {
  const std::size_t frame_bytes = frame_wire(1)->total_size();
  boost::asio::io_context io;
  auto guard = boost::asio::make_work_guard(io);
  SubscribeService service;
  net::ServerOptions o;
  o.session.max_queued_frame_bytes = 3 * frame_bytes;  // three frames, whatever the counts allow
  auto server = std::make_unique<net::Server>(io.get_executor(), o, service);
  auto port = server->listen();
  REQUIRE(port.ok());
  server->start();
  std::thread thread([&] { io.run(); });
  RawSocket s(*port);
  REQUIRE(s.hello());
  Envelope sub;
  sub.set_request_id(2);
  sub.mutable_subscribe()->set_queue_depth(8);
  s.send(sub);
  auto ok = s.receive();
  REQUIRE(ok);
  std::promise<void> release, stalled;
  boost::asio::post(io, [&] {
    stalled.set_value();
    release.get_future().wait();
  });
  stalled.get_future().wait();
  const std::uint64_t dropped_before = server->frames_dropped();
  for (std::uint64_t i = 1; i <= 10; ++i) server->publish_frame(frame_wire(i));
  CHECK(server->frames_dropped() - dropped_before == 7);
  release.set_value();
  for (std::uint64_t k = 8; k <= 10; ++k) {
    auto e = s.receive();
    REQUIRE(e);
    REQUIRE(e->body_case() == Envelope::kFrame);
    CHECK(e->frame().header().sequence() == k);
  }
  server->stop(std::chrono::milliseconds(200));
  guard.reset();
  io.stop();
  thread.join();
}
