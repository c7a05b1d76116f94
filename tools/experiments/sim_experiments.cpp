// sim_experiments: figures of the simulated SEM's signal model against the thesis, read from
// the simulator's truth (true SNR of each frame) and from frame statistics.
//   sim_experiments snr-mag      SNR vs magnification (thesis fig. 3.16) for gold on carbon
//                                (10k-30k x) and the chessboard rig (250-1000 x), 360 ns
//   sim_experiments snr-kv       SNR and mean signal vs accelerating voltage (SE yield curve)
//   sim_experiments repeat       noise std vs truth for frame_repeat / line_repeat 1, 4, 16
//   sim_experiments defaults     true SNR at each specimen's default operating point
//   sim_experiments artefacts    the fast_scan_real_detector preset at the default operating
//                                point: the truth's noise split for 8 seeds from --seed, and
//                                the default SNR estimator's reading of the same frames
// Options: --seed N (default 1), --frames N (frames averaged per point, default 3).
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semservo/sim/world.hpp"
#include "semservo/vision/snr.hpp"

using namespace semservo;

namespace {

struct Opts {
  std::uint64_t seed = 1;
  int frames = 3;
};

std::shared_ptr<sim::World> make_world(const std::string& specimen, const Opts& o,
                                       bool noise = true) {
  sim::WorldConfig c;
  c.specimen = specimen;
  c.seed = o.seed;
  c.drift = "none";
  c.shot_noise = noise;
  if (!noise) c.detector_noise = 0;
  auto w = sim::World::create(c);
  if (!w) {
    std::fprintf(stderr, "sim_experiments: %s\n", w.error().message().c_str());
    std::exit(2);
  }
  return *w;
}

void set(sim::World& w, const char* name, double v) {
  if (auto st = w.set_param(name, v)) {
    std::fprintf(stderr, "sim_experiments: %s\n", st.message().c_str());
    std::exit(2);
  }
}

double mean_snr(sim::World& w, int frames, double* mean_grey = nullptr) {
  double s = 0, g = 0;
  for (int i = 0; i < frames; ++i) {
    auto f = w.acquire();
    if (!f) {
      std::fprintf(stderr, "sim_experiments: %s\n", f.error().message().c_str());
      std::exit(2);
    }
    s += w.truth().snr_db;
    g += cv::mean((*f)->image)[0];
  }
  if (mean_grey) *mean_grey = g / frames;
  return s / frames;
}

void snr_mag(const Opts& o) {
  std::printf("# SNR vs magnification (thesis fig. 3.16), 512 x 512, 360 ns, defaults otherwise\n");
  std::printf("specimen        mag      pixel_nm  snr_db\n");
  auto w = make_world("gold_on_carbon", o);
  for (int m = 10000; m <= 30000; m += 2000) {
    set(*w, "magnification", m);
    std::printf("gold_on_carbon  %-8d %-9.2f %.2f\n", m, 212.3e3 / m, mean_snr(*w, o.frames));
  }
  auto c = make_world("chessboard", o);
  for (int m = 250; m <= 1000; m += 75) {
    set(*c, "magnification", m);
    std::printf("chessboard      %-8d %-9.1f %.2f\n", m, 212.3e3 / m, mean_snr(*c, o.frames));
  }
}

void snr_kv(const Opts& o) {
  std::printf(
      "# SNR and mean grey vs accelerating voltage, gold on carbon 10,000x and chessboard 1000x\n");
  std::printf("specimen        kv     snr_db  mean_grey\n");
  for (const char* sp : {"gold_on_carbon", "chessboard"}) {
    auto w = make_world(sp, o);
    for (double kv : {0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0, 30.0}) {
      set(*w, "beam_kv", kv);
      double g = 0;
      const double snr = mean_snr(*w, o.frames, &g);
      std::printf("%-15s %-6.1f %-7.2f %.1f\n", sp, kv, snr, g);
    }
  }
}

void repeat(const Opts& o) {
  std::printf(
      "# noise std vs the noise-free render, chessboard 1000x, 256 x 256, 16 bit, 360 ns\n");
  std::printf("param          N    noise_std  ratio_to_N1  expected  snr_db\n");
  for (const char* param : {"frame_repeat", "line_repeat"}) {
    double base = 0;
    for (int n : {1, 4, 16}) {
      auto clean = make_world("chessboard", o, false);
      auto noisy = make_world("chessboard", o, true);
      for (auto* w : {clean.get(), noisy.get()}) {
        set(*w, "width", 256);
        set(*w, "height", 256);
        set(*w, "bit_depth", 16);
        set(*w, "brightness", 40);
        set(*w, param, n);
      }
      auto a = clean->acquire(), b = noisy->acquire();
      if (!a || !b) std::exit(2);
      cv::Mat fa, fb;
      (*a)->image.convertTo(fa, CV_64F);
      (*b)->image.convertTo(fb, CV_64F);
      cv::Scalar m, sd;
      cv::meanStdDev(fb - fa, m, sd);
      if (n == 1) base = sd[0];
      std::printf("%-14s %-4d %-10.1f %-12.3f %-9.3f %.2f\n", param, n, sd[0], sd[0] / base,
                  1.0 / std::sqrt(n), noisy->truth().snr_db);
    }
  }
}

void defaults(const Opts& o) {
  std::printf("# true SNR at each specimen's default operating point (512 x 512, 360 ns)\n");
  std::printf("specimen            mag     kv    snr_db  mean_grey\n");
  for (const char* sp :
       {"gold_on_carbon", "chessboard", "microparts", "gripper_over_parts", "sio2_charging"}) {
    auto w = make_world(sp, o);
    double g = 0;
    const double snr = mean_snr(*w, o.frames, &g);
    std::printf("%-19s %-7.0f %-5.0f %-7.2f %.1f\n", sp, *w->get_param("magnification"),
                *w->get_param("beam_kv"), snr, g);
  }
}

void artefacts(const Opts& o) {
  std::printf("# preset fast_scan_real_detector, gold on carbon 512 x 512, 360 ns, 8 bit\n");
  std::printf(
      "seed frame snr_db  total  white  offset gain  hum   line_frac scan_corr jitter_px "
      "snr_db_none | est_snr_db est_line_frac est_scan_corr est_jitter_px\n");
  for (std::uint64_t seed = o.seed; seed < o.seed + 8; ++seed) {
    sim::WorldConfig c;
    c.seed = seed;
    sim::World plain(c);
    c.artefacts = sim::ScanArtefacts::preset("fast_scan_real_detector");
    sim::World w(c);
    for (int f = 0; f < o.frames; ++f) {
      auto frame = w.acquire();
      if (!frame || !plain.acquire()) std::exit(2);
      const vision::SnrEstimate e = vision::estimate_snr((*frame)->image);
      const sim::Truth t = w.truth();
      const sim::Truth::Noise& n = t.noise;
      std::printf(
          "%-4llu %-5d %-7.2f %-6.2f %-6.2f %-6.2f %-5.2f %-5.2f %-9.3f %-9.3f %-9.3f %-11.2f | "
          "%-10.2f %-13.3f %-13.3f %.3f\n",
          static_cast<unsigned long long>(seed), f, t.snr_db, n.total_std, n.white_std,
          n.line_offset_std, n.line_gain_std, n.hum_std, n.line_noise_fraction, n.scan_correlation,
          n.jitter_px_rms, plain.truth().snr_db, e.snr_db, e.line_noise_fraction,
          e.scan_correlation, e.jitter_px);
    }
  }
}

}  // namespace

int main(int argc, char** argv) {
  Opts o;
  std::string what = argc > 1 ? argv[1] : "";
  for (int i = 2; i + 1 < argc; i += 2) {
    if (!std::strcmp(argv[i], "--seed"))
      o.seed = std::strtoull(argv[i + 1], nullptr, 10);
    else if (!std::strcmp(argv[i], "--frames"))
      o.frames = std::max(1, std::atoi(argv[i + 1]));
    else {
      std::fprintf(stderr, "sim_experiments: unknown option %s\n", argv[i]);
      return 2;
    }
  }
  if (what == "snr-mag")
    snr_mag(o);
  else if (what == "snr-kv")
    snr_kv(o);
  else if (what == "repeat")
    repeat(o);
  else if (what == "defaults")
    defaults(o);
  else if (what == "artefacts")
    artefacts(o);
  else {
    std::fprintf(stderr,
                 "usage: sim_experiments snr-mag|snr-kv|repeat|defaults|artefacts [--seed N] "
                 "[--frames N]\n");
    return 2;
  }
  return 0;
}
