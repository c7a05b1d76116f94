#include <catch2/catch.hpp>
#include <thread>

#include "semservo/core/frame_queue.hpp"

using namespace semservo::core;
using namespace std::chrono_literals;

static FramePtr make(std::uint64_t seq) {
  auto f = std::make_shared<Frame>();
  f->header.sequence = seq;
  return f;
}

TEST_CASE("drop_oldest keeps the newest frames and counts drops", "[unit][core]") {
  FrameQueue q(3);
  for (std::uint64_t i = 1; i <= 10; ++i) q.push(make(i));
  REQUIRE(q.size() == 3);
  REQUIRE(q.dropped() == 7);
  for (std::uint64_t want : {8u, 9u, 10u}) {
    auto f = q.pop(0ms);
    REQUIRE(f);
    CHECK((*f)->header.sequence == want);
  }
  CHECK_FALSE(q.pop(1ms));
}

TEST_CASE("block policy waits for room and never drops", "[unit][core]") {
  FrameQueue q(2, QueuePolicy::block);
  std::thread producer([&] {
    for (std::uint64_t i = 1; i <= 50; ++i) q.push(make(i));
  });
  for (std::uint64_t want = 1; want <= 50; ++want) {
    auto f = q.pop(2000ms);
    REQUIRE(f);
    REQUIRE((*f)->header.sequence == want);
  }
  producer.join();
  CHECK(q.dropped() == 0);
}

TEST_CASE("close wakes a waiting consumer", "[unit][core]") {
  FrameQueue q(2);
  std::thread closer([&] {
    std::this_thread::sleep_for(20ms);
    q.close();
  });
  CHECK_FALSE(q.pop(5000ms));
  closer.join();
  CHECK(q.closed());
}

TEST_CASE("zero capacity is refused", "[unit][core]") {
  CHECK_THROWS_AS(FrameQueue(0), std::invalid_argument);
}
