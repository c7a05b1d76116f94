// A scan thread may still be rendering while its process exits (an in-process image server that
// is not stopped before exit(), as libFuzzer ends the daemon fuzz targets): the simulator's
// shot-noise table must stay valid while static destructors run. Its own executable, so the
// table is first built inside the child, after the check below is registered to run at exit.
#include <malloc.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>

#include <catch2/catch.hpp>

#include "semservo/sim/random.hpp"

namespace {
/// Mean of Poisson deviates at mean 5 drawn through the tabulated (per-pixel) path.
double mean_of_draws() {
  const auto& poisson = semservo::sim::SmallPoisson::instance();
  std::uint64_t x = 0x9e3779b97f4a7c15ull;
  double sum = 0;
  constexpr int n = 40000;
  for (int i = 0; i < n; ++i) {
    x ^= x << 13;
    x ^= x >> 7;
    x ^= x << 17;
    sum += poisson(5.0f, x);
  }
  return sum / n;
}

bool near_five(double m) { return std::abs(m - 5.0) < 0.1; }

// Runs after the destructors of every static built after it was registered.
void check_at_exit() { std::_Exit(near_five(mean_of_draws()) ? 0 : 3); }
}  // namespace

TEST_CASE("the shot-noise table still draws correctly while the process exits", "[unit][sim]") {
  const pid_t pid = ::fork();
  REQUIRE(pid >= 0);
  if (pid == 0) {
    ::mallopt(M_PERTURB, 0xa5);  // freed memory is overwritten, so a read of it shows
    std::atexit(check_at_exit);
    if (!near_five(mean_of_draws())) std::_Exit(2);  // builds the table: after the atexit
    std::exit(0);
  }
  int status = 0;
  REQUIRE(::waitpid(pid, &status, 0) == pid);
  INFO("child status " << status
                       << " (exit 2: wrong draws before exit, 3: wrong draws during exit)");
  REQUIRE(WIFEXITED(status));
  CHECK(WEXITSTATUS(status) == 0);
}
