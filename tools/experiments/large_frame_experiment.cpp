// A thesis-size frame (default 16384 x 16384, 16 bit: 512 MiB) end to end: what the simulated
// SEM costs to render it, and how long it takes from image server through control server to a
// client (line blocks on both hops, reassembled twice), with the process's peak memory.
// All three run in this process on loopback, so peak RSS covers the image server's frame, the
// control server's reassembled copy and the client's.
//   large_frame_experiment [--size N] [--bits 8|16] [--frames K] [--no-render]
#include <sys/resource.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <thread>

#include <spdlog/spdlog.h>

#include "playback_scan.hpp"
#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/sim/sim_scan_controller.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/tasks/service.hpp"

using namespace semservo;
using Clock = std::chrono::steady_clock;

namespace {
double peak_rss_mib() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss / 1024.0;
}
double secs(Clock::time_point a) { return std::chrono::duration<double>(Clock::now() - a).count(); }

/// Hands out one pre-rendered frame, renumbered, every `period`.
class OneFrameScan final : public experiments::PlaybackScanController {
 public:
  OneFrameScan(core::FramePtr f, std::chrono::milliseconds period)
      : PlaybackScanController("one-frame", period), f_(std::move(f)) {}

 private:
  std::shared_ptr<core::Frame> frame(std::uint64_t) override {
    return std::make_shared<core::Frame>(*f_);  // shares the pixels
  }

  core::FramePtr f_;
};
}  // namespace

int main(int argc, char** argv) {
  int n = 16384, bits = 16, frames = 3;
  bool render = true;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--size" && i + 1 < argc)
      n = std::atoi(argv[++i]);
    else if (a == "--bits" && i + 1 < argc)
      bits = std::atoi(argv[++i]);
    else if (a == "--frames" && i + 1 < argc)
      frames = std::atoi(argv[++i]);
    else if (a == "--no-render")
      render = false;
    else {
      std::fprintf(stderr, "usage: %s [--size N] [--bits 8|16] [--frames K] [--no-render]\n",
                   argv[0]);
      return 2;
    }
  }
  spdlog::set_level(spdlog::level::warn);
  const double mib = static_cast<double>(n) * n * (bits / 8) / (1 << 20);
  std::printf("frame %dx%d at %d bit: %.0f MiB\n", n, n, bits, mib);

  core::FramePtr frame;
  if (render) {
    sim::WorldConfig cfg;
    cfg.real_time = false;
    sim::World w(cfg);
    for (auto [k, v] : {std::pair{"width", n}, {"height", n}, {"bit_depth", bits}}) {
      if (auto st = w.set_param(k, v)) {
        std::fprintf(stderr, "set %s: %s\n", k, st.message().c_str());
        return 1;
      }
    }
    const auto t0 = Clock::now();
    auto r = w.acquire();
    if (!r) {
      std::fprintf(stderr, "render: %s\n", r.error().message().c_str());
      return 1;
    }
    std::printf("sim render: %.1f s wall, peak RSS %.0f MiB (the scan it simulates: %.1f s)\n",
                secs(t0), peak_rss_mib(),
                ((*r)->header.scan_end_ns - (*r)->header.scan_start_ns) * 1e-9);
    frame = *r;
  } else {
    auto f = std::make_shared<core::Frame>();
    f->header.width = f->header.height = n;
    f->header.bit_depth = bits;
    f->image.create(n, n, bits == 16 ? CV_16UC1 : CV_8UC1);
    for (int y = 0; y < n; ++y)
      std::memset(f->image.ptr(y), y & 0xff, f->image.cols * f->image.elemSize());
    frame = f;
  }

  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  image_server::Backend be;
  be.scan = std::make_unique<OneFrameScan>(frame, std::chrono::milliseconds(200));
  image_server::ImageServer image(io, std::move(be));
  auto ip = image.start();
  if (!ip) return std::fprintf(stderr, "%s\n", ip.error().message().c_str()), 1;
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  control_server::ControlServer control(co, tasks::make_task_service);
  auto cp = control.start();
  if (!cp) return std::fprintf(stderr, "%s\n", cp.error().message().c_str()), 1;
  client::Client c;
  if (auto st = c.connect("127.0.0.1", *cp))
    return std::fprintf(stderr, "%s\n", st.message().c_str()), 1;
  auto q = std::make_shared<core::FrameQueue>(1, core::QueuePolicy::drop_oldest);
  if (auto st = c.subscribe(q, 1)) return std::fprintf(stderr, "%s\n", st.message().c_str()), 1;
  const auto t0 = Clock::now();
  int got = 0;
  for (; got < frames; ++got) {
    const auto t = Clock::now();
    auto f = q->pop(std::chrono::milliseconds(60000));
    if (!f) {
      std::fprintf(stderr, "no frame within 60 s\n");
      return 1;
    }
    const bool same = (*f)->image.size() == frame->image.size() &&
                      cv::norm((*f)->image, frame->image, cv::NORM_INF) == 0;
    std::printf("frame %llu: %s after %.2f s, pixels %s\n",
                static_cast<unsigned long long>((*f)->header.sequence), got ? "next" : "first",
                secs(t), same ? "identical" : "DIFFER");
    if (!same) return 1;
  }
  std::printf("%d frames streamed in %.2f s (%.0f MiB/s through both hops); peak RSS %.0f MiB\n",
              got, secs(t0), got * mib / secs(t0), peak_rss_mib());
  c.unsubscribe();
  const auto tg = Clock::now();
  auto g = c.grab(true, std::chrono::milliseconds(60000));
  if (!g) return std::fprintf(stderr, "grab --new: %s\n", g.error().message().c_str()), 1;
  std::printf("grab --new: %dx%d in %.2f s; peak RSS %.0f MiB\n", (*g)->image.cols,
              (*g)->image.rows, secs(tg), peak_rss_mib());
  c.close();
  control.stop();
  image.stop();
  return 0;
}
