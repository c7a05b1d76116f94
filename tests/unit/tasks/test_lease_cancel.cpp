// The hardware lease (held by a guard) and cancellation (a stop_source under CancelToken).
#include <atomic>
#include <chrono>
#include <stdexcept>
#include <thread>

#include <catch2/catch.hpp>

#include "semservo/tasks/lease.hpp"
#include "semservo/tasks/task.hpp"

using namespace semservo::tasks;
using namespace std::chrono_literals;

TEST_CASE("the hardware lease is given back however its guard goes", "[unit][tasks][lease]") {
  HardwareLease lease;
  CHECK_FALSE(lease.holder());
  {
    auto g = lease.acquire(HardwareLease::Holder::run("r1"));
    REQUIRE(lease.holder());
    CHECK(lease.holder()->id() == "r1");
    CHECK_FALSE(lease.holder()->is_manual());
    CHECK_THROWS_AS(lease.acquire(HardwareLease::Holder::manual()), std::logic_error);
  }
  CHECK_FALSE(lease.holder());

  // An exception thrown while it is held.
  try {
    auto g = lease.acquire(HardwareLease::Holder::manual());
    CHECK(lease.holder()->id() == "manual");
    throw std::runtime_error("driver fault");
  } catch (const std::runtime_error&) {
  }
  CHECK_FALSE(lease.holder());

  // Moved into another owner (a run's thread), released once, there.
  HardwareLease::Guard outer;
  {
    auto g = lease.acquire(HardwareLease::Holder::run("r2"));
    outer = std::move(g);
  }
  CHECK(lease.holder()->id() == "r2");
  outer.release();
  CHECK_FALSE(lease.holder());
  outer.release();  // an empty guard gives back nothing
  auto again = lease.acquire(HardwareLease::Holder::run("r3"));
  CHECK(again);
}

TEST_CASE("a cancel wakes a sleep and a stop_token wait at once, and runs its callbacks",
          "[unit][tasks][cancel]") {
  CancelToken token;
  CHECK_FALSE(token.cancelled());
  CHECK_FALSE(token.sleep_for(1ms));
  CHECK_FALSE(token.token().stop_requested());

  std::atomic<int> calls{0};
  token.on_cancel([&] { ++calls; });
  const auto t0 = std::chrono::steady_clock::now();
  std::thread canceller([&] {
    std::this_thread::sleep_for(50ms);
    token.cancel("cancelled by test");
  });
  CHECK(token.sleep_for(30s));
  const auto waited = std::chrono::steady_clock::now() - t0;
  canceller.join();
  CHECK(waited < 10s);
  CHECK(token.cancelled());
  CHECK(token.token().stop_requested());
  CHECK(token.reason() == "cancelled by test");
  CHECK(calls == 1);

  // The first reason stays; a callback registered afterwards runs at once; sleeps return at once.
  token.cancel("again");
  CHECK(token.reason() == "cancelled by test");
  token.on_cancel([&] { ++calls; });
  CHECK(calls == 2);
  CHECK(token.sleep_for(30s));
}
