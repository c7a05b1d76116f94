// stig_experiments: the simulator's astigmatism as the stigmation tasks see it.
//   stig_experiments landscape   normalised variance and least directional sharpness over
//                                stigmator_x through the true best, at
//                                the best focus and defocused by 23, 46 and 69 um (0.5, 1, 1.5
//                                focus steps), with stigmator_y at its best and 35 % off
//   stig_experiments structure   normalised variance and structure with both stigmators off
// Options: --seed N (default 1), --size N (frame side, default 256).
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>

#include "semservo/sim/world.hpp"
#include "semservo/vision/directional_sharpness.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

using namespace semservo;

namespace {

struct Opts {
  std::uint64_t seed = 1;
  int size = 256;
};

void set(sim::World& w, const char* name, double v) {
  if (auto st = w.set_param(name, v)) {
    std::fprintf(stderr, "stig_experiments: %s\n", st.message().c_str());
    std::exit(2);
  }
}

/// The preset visible_10kx at 10,000x, o.size px square, 2 us dwell, no drift.
std::unique_ptr<sim::World> make_world(const Opts& o) {
  sim::WorldConfig c;
  c.seed = o.seed;
  c.drift = "none";
  c.apply_astigmatism_preset("visible_10kx");
  auto w = std::make_unique<sim::World>(c);
  set(*w, "width", o.size);
  set(*w, "height", o.size);
  set(*w, "dwell_ns", 2000);
  return w;
}

/// A frame's normalised variance, or with `least` its least directional sharpness.
double score(sim::World& w, bool least) {
  auto f = w.acquire();
  if (!f) {
    std::fprintf(stderr, "stig_experiments: %s\n", f.error().message().c_str());
    std::exit(2);
  }
  return least ? vision::directional_sharpness((*f)->image).least
               : vision::sharpness((*f)->image, vision::SharpnessFunction::normalized_variance);
}

void landscape(const Opts& o) {
  auto wp = make_world(o);
  sim::World& w = *wp;
  const sim::Truth t = w.truth();
  std::printf("best focus %.2f (WD %.4f mm), best stigmators %.2f / %.2f %%\n", t.best_focus_step,
              t.wd_mm, t.best_stigmator_x, t.best_stigmator_y);
  std::printf("| dz (um) | y off (%%) |");
  for (int dx = -60; dx <= 60; dx += 10) std::printf(" %+d |", dx);
  std::printf("\n");
  for (bool least : {false, true})
    for (double dz : {0.0, 23.0, 46.0, 69.0}) {
      for (double dy : {0.0, 35.0}) {
        set(w, "wd_mm", t.wd_mm + dz * 1e-3);
        set(w, "stigmator_y", t.best_stigmator_y + dy);
        std::printf("| %s %.0f | %.0f |", least ? "least-dir" : "norm-var", dz, dy);
        for (int dx = -60; dx <= 60; dx += 10) {
          set(w, "stigmator_x", t.best_stigmator_x + dx);
          std::printf(" %.4g |", score(w, least));
        }
        std::printf("\n");
      }
    }
}

/// Sharpness and structure (the quality gate's measure) with both stigmators off by `off` %.
void structure(const Opts& o) {
  auto wp = make_world(o);
  sim::World& w = *wp;
  const sim::Truth t = w.truth();
  set(w, "wd_mm", t.wd_mm);
  std::printf("| off (%%) | normalised variance | structure (sigma) |\n|---|---|---|\n");
  for (double off : {0.0, 10.0, 20.0, 30.0, 40.0, 60.0}) {
    set(w, "stigmator_x", t.best_stigmator_x + off);
    set(w, "stigmator_y", t.best_stigmator_y - off);
    auto f = w.acquire();
    if (!f) std::exit(2);
    std::printf("| %.0f | %.4f | %.1f |\n", off,
                vision::sharpness((*f)->image, vision::SharpnessFunction::normalized_variance),
                vision::estimate_structure((*f)->image).sigma);
  }
}

}  // namespace

int main(int argc, char** argv) {
  Opts o;
  std::string mode = argc > 1 ? argv[1] : "";
  for (int i = 2; i + 1 < argc; i += 2) {
    if (!std::strcmp(argv[i], "--seed")) o.seed = std::strtoull(argv[i + 1], nullptr, 10);
    if (!std::strcmp(argv[i], "--size")) o.size = std::atoi(argv[i + 1]);
  }
  if (mode == "structure") {
    structure(o);
    return 0;
  }
  if (mode == "landscape") {
    landscape(o);
    return 0;
  }
  std::fprintf(stderr, "usage: stig_experiments landscape [--seed N] [--size N]\n");
  return 2;
}
