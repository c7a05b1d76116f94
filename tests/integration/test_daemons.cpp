// Both daemons in-process on ephemeral loopback ports, driven through client_lib.
#include <catch2/catch.hpp>

#include <algorithm>
#include <atomic>
#include <mutex>
#include <thread>
#include <vector>

#include "playback_scan.hpp"
#include "semservo/hw/scan_controller.hpp"
#include "semservo/image_server/synthetic_scan_controller.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/tasks/service.hpp"
#include "semservo_test/loopback_rig.hpp"

using namespace semservo;
using namespace std::chrono_literals;
using test::LoopbackRig;

TEST_CASE("a subscriber receives ordered frames that carry their settings", "[integration]") {
  LoopbackRig rig;
  auto c = rig.client();
  CHECK(c->hello().software().find("semservo-control-server") == 0);
  auto q = std::make_shared<core::FrameQueue>(64, core::QueuePolicy::block);
  REQUIRE_FALSE(c->subscribe(q));
  std::uint64_t last = 0;
  for (int i = 0; i < 20; ++i) {
    auto f = q->pop(3000ms);
    REQUIRE(f);
    const auto& h = (*f)->header;
    CHECK(h.sequence > last);
    last = h.sequence;
    CHECK(h.width == 128);
    CHECK(h.height == 128);
    CHECK((*f)->image.cols == 128);
    CHECK(h.pixel_size_nm ==
          Approx(image_server::SyntheticScanController::pixel_size_nm(5000, 128)));
    // Frame time is dwell x pixels: 100 ns x 128 x 128 = 1.64 ms.
    CHECK(h.scan_end_ns - h.scan_start_ns == 1'638'400);
  }
  auto st = c->status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());
  CHECK(st->frames_received() >= 20);
  CHECK(st->frame_rate_hz() > 50);
}

TEST_CASE("once unsubscribe returns, the frame callback is not running and is not called again",
          "[integration]") {
  // Small queues and socket buffers, so the reply to unsubscribe waits behind a few frames only
  // (each takes the callback 50 ms), and frames still queued at the server follow it.
  test::RigOptions o;
  o.control_queue_depth = 2;
  o.control_send_buffer_bytes = 64 * 1024;
  LoopbackRig rig(o);
  client::ClientOptions co;
  co.session.socket_receive_buffer_bytes = 64 * 1024;
  auto c = rig.client(co);
  std::atomic<bool> inside{false};
  std::atomic<int> calls{0};
  REQUIRE_FALSE(c->subscribe(
      [&](const core::FramePtr&) {
        inside = true;
        ++calls;
        std::this_thread::sleep_for(50ms);
        inside = false;
      },
      2));
  REQUIRE(LoopbackRig::eventually([&] { return calls.load() >= 3; }));
  REQUIRE_FALSE(c->unsubscribe());
  CHECK_FALSE(inside.load());
  const int after = calls.load();
  std::this_thread::sleep_for(300ms);
  CHECK(calls.load() == after);
}

TEST_CASE("set then get a parameter, frames from effective_from_sequence on use it",
          "[integration]") {
  LoopbackRig rig;
  auto c = rig.client();
  auto r = c->set_param("magnification", 20000);
  REQUIRE(r.ok());
  CHECK(r->param().value().number() == 20000);
  CHECK(r->effective_from_sequence() > 0);
  auto g = c->get_param("magnification");
  REQUIRE(g.ok());
  CHECK(g->value().number() == 20000);
  CHECK(g->unit() == "x");
  // Every frame at or after the effective sequence carries the new magnification and pixel size.
  auto q = std::make_shared<core::FrameQueue>(256, core::QueuePolicy::block);
  REQUIRE_FALSE(c->subscribe(q));
  int checked = 0;
  while (checked < 10) {
    auto f = q->pop(3000ms);
    REQUIRE(f);
    if ((*f)->header.sequence < r->effective_from_sequence()) continue;
    CHECK((*f)->header.magnification == 20000);
    CHECK((*f)->header.settings_generation >= r->settings_generation());
    CHECK((*f)->header.pixel_size_nm == Approx(212.3e3 / 20000 * 4));
    ++checked;
  }
  auto all = c->get_all_params();
  REQUIRE(all.ok());
  CHECK(all->size() >= 20);
}

TEST_CASE("invalid parameters are rejected naming the parameter, value and range",
          "[integration]") {
  LoopbackRig rig;
  auto c = rig.client();
  auto before = c->get_param("dwell_ns");
  REQUIRE(before.ok());
  auto r = c->set_param("dwell_ns", -5);
  REQUIRE_FALSE(r.ok());
  CHECK(r.error().code == core::make_error_code(core::Errc::out_of_range));
  CHECK_THAT(r.error().message(), Catch::Contains("dwell_ns") && Catch::Contains("-5") &&
                                      Catch::Contains("[50, 1000000]"));
  auto ap = c->set_param("aperture_um", 40);
  REQUIRE_FALSE(ap.ok());
  CHECK_THAT(ap.error().message(), Catch::Contains("30, 50, 70, 100"));
  auto unknown = c->set_param("warp_drive", 9);
  REQUIRE_FALSE(unknown.ok());
  CHECK(unknown.error().code == core::make_error_code(core::Errc::not_found));
  CHECK_THAT(unknown.error().message(), Catch::Contains("warp_drive"));
  auto after = c->get_param("dwell_ns");
  REQUIRE(after.ok());
  CHECK(after->value().number() == before->value().number());
  // The synthetic backend has no ground truth.
  auto t = c->truth_json();
  REQUIRE_FALSE(t.ok());
  CHECK_THAT(t.error().message(), Catch::Contains("--backend sim"));
}

TEST_CASE("grab returns the latest frame, or a newer one on request", "[integration]") {
  LoopbackRig rig;
  auto c = rig.client();
  auto a = c->grab(true, 3000ms);
  REQUIRE(a.ok());
  auto b = c->grab(true, 3000ms);
  REQUIRE(b.ok());
  CHECK((*b)->header.sequence > (*a)->header.sequence);
  auto l = c->grab(false);
  REQUIRE(l.ok());
  CHECK((*l)->header.sequence >= (*b)->header.sequence);
}

namespace {
std::int64_t wall_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}
}  // namespace

// Frames of 40-170 ms (the synthetic backend scans in real time, dwell x pixels), so a set lands
// inside a scan: the frame being scanned then carries the old settings and must not answer a
// grab --new issued after the set was acknowledged.
TEST_CASE("grab --new after set returns a frame scanned after the request with the new settings",
          "[integration]") {
  test::RigOptions o;
  o.width = 256;
  o.height = 256;
  o.dwell_ns = 600;
  LoopbackRig rig(o);
  struct Step {
    const char* name;
    double value;
  };
  const std::vector<std::vector<Step>> pairs = {{{"dwell_ns", 2600}},
                                                {{"focus_step", 1800}},
                                                {{"magnification", 20000}},
                                                {{"dwell_ns", 700}},
                                                {{"focus_step", 900}},
                                                {{"magnification", 8000}},
                                                {{"width", 384}, {"height", 200}}};
  auto value_in = [](const core::FrameHeader& h, const std::string& n) -> double {
    if (n == "dwell_ns") return h.dwell_ns;
    if (n == "focus_step") return h.focus_step;
    if (n == "magnification") return h.magnification;
    if (n == "width") return h.raster_width;
    if (n == "height") return h.raster_height;
    return -1;
  };
  // Through the control server (as a user's client), and straight from the image server.
  for (const std::uint16_t port : {rig.control_port(), rig.image_port()}) {
    client::Client c;
    REQUIRE_FALSE(c.connect("127.0.0.1", port));
    for (const auto& steps : pairs) {
      std::uint64_t effective = 0, generation = 0;
      for (const auto& st : steps) {
        auto r = c.set_param(st.name, st.value);
        REQUIRE(r.ok());
        effective = std::max(effective, r->effective_from_sequence());
        generation = std::max(generation, r->settings_generation());
      }
      const std::int64_t asked_ns = wall_ns();
      auto f = c.grab(true, 5000ms);
      INFO("port " << port << ", " << steps.front().name << " = " << steps.front().value);
      REQUIRE(f.ok());
      const auto& h = (*f)->header;
      for (const auto& st : steps) CHECK(value_in(h, st.name) == st.value);
      CHECK(h.sequence >= effective);
      CHECK(h.settings_generation >= generation);
      CHECK(h.scan_start_ns >= asked_ns);
    }
    // Both halves of a width + height pair are in the frame's size.
    auto f = c.grab(false);
    REQUIRE(f.ok());
    CHECK((*f)->image.cols == 384);
    CHECK((*f)->image.rows == 200);
    REQUIRE(c.set_param("width", 256).ok());
    REQUIRE(c.set_param("height", 256).ok());
  }
}

// The servers' own rule, without the client's check: a raw grab{wait_new} after a set.
TEST_CASE("the servers answer grab{wait_new} only with a frame scanned after it arrived",
          "[integration]") {
  test::RigOptions o;
  o.width = 256;
  o.height = 256;
  o.dwell_ns = 600;
  LoopbackRig rig(o);
  for (const std::uint16_t port : {rig.control_port(), rig.image_port()}) {
    client::Client c;
    REQUIRE_FALSE(c.connect("127.0.0.1", port));
    for (int i = 0; i < 4; ++i) {
      const double dwell = i % 2 ? 600 : 1200;
      auto r = c.set_param("dwell_ns", dwell);
      REQUIRE(r.ok());
      net::Envelope env;
      env.mutable_grab()->set_wait_new(true);
      env.mutable_grab()->set_timeout_ms(5000);
      const std::int64_t asked_ns = wall_ns();
      auto reply = c.request(env, 7000ms);
      REQUIRE(reply.ok());
      REQUIRE(reply->body_case() == net::Envelope::kFrame);
      const auto& h = reply->frame().header();
      INFO("port " << port << ", dwell " << dwell);
      CHECK(h.dwell_ns() == dwell);
      CHECK(h.sequence() >= r->effective_from_sequence());
      CHECK(h.settings_generation() >= r->settings_generation());
      CHECK(h.scan_start_ns() >= asked_ns);
    }
  }
}

// The synthetic backend records the same parameters as the simulator does.
TEST_CASE("synthetic frames carry every imaging parameter in their header", "[integration]") {
  image_server::SyntheticScanController::Options so;
  so.real_time = false;
  image_server::SyntheticScanController scan(so);
  const std::vector<std::pair<const char*, double>> set = {{"brightness", 41},
                                                           {"contrast", 63},
                                                           {"stigmator_x", 12.5},
                                                           {"stigmator_y", -8},
                                                           {"aperture_um", 70},
                                                           {"width", 200},
                                                           {"height", 160},
                                                           {"scan_x", 8},
                                                           {"scan_y", 4},
                                                           {"scan_w", 120},
                                                           {"scan_h", 96},
                                                           {"scan_step", 2},
                                                           {"beam_shift_x_um", 1.5},
                                                           {"beam_shift_y_um", -2.25}};
  for (const auto& [n, v] : set) REQUIRE_FALSE(scan.set(n, v));
  auto f = scan.acquire();
  REQUIRE(f.ok());
  const auto& h = (*f)->header;
  CHECK(h.brightness == 41);
  CHECK(h.contrast == 63);
  CHECK(h.stigmator_x == 12.5);
  CHECK(h.stigmator_y == -8);
  CHECK(h.aperture_um == 70);
  CHECK(h.raster_width == 200);
  CHECK(h.raster_height == 160);
  CHECK(h.scan_x == 8);
  CHECK(h.scan_y == 4);
  CHECK(h.scan_w == 120);
  CHECK(h.scan_h == 96);
  CHECK(h.scan_step == 2);
  CHECK(h.beam_shift_x_um == 1.5);
  CHECK(h.beam_shift_y_um == -2.25);
  CHECK(h.width == 60);
  CHECK(h.height == 48);
}

TEST_CASE("the control server survives an image-server restart and frames resume",
          "[integration]") {
  LoopbackRig rig;
  auto c = rig.client();
  std::atomic<std::uint64_t> got{0}, last_seq{0};
  std::atomic<bool> ordered{true};
  REQUIRE_FALSE(c->subscribe([&](const core::FramePtr& f) {
    ++got;
    last_seq = f->header.sequence;
  }));
  REQUIRE(LoopbackRig::eventually([&] { return got.load() >= 5; }));

  rig.stop_image_server();
  REQUIRE(LoopbackRig::eventually([&] {
    auto st = c->status();
    return st.ok() && !st->image_server_connected();
  }));
  auto down = c->set_param("focus_step", 2000);
  REQUIRE_FALSE(down.ok());
  CHECK(down.error().code == core::make_error_code(core::Errc::unavailable));
  CHECK_THAT(down.error().message(), Catch::Contains("image server"));
  const auto before = got.load();

  rig.start_image_server();  // same port, fresh sequence numbers
  REQUIRE(LoopbackRig::eventually([&] { return got.load() >= before + 5; }, 10000ms));
  auto st = c->status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());
  CHECK(st->reconnects() >= 1);
  CHECK(c->set_param("focus_step", 2000).ok());
}

TEST_CASE("a slow subscriber gets the newest frames and the drops are counted",
          "[integration][slow]") {
  // 512x512 frames at 50 ns dwell: a new frame every 13 ms. The client takes at least 100 ms
  // per frame and holds each one until the image server has produced 5 more, so it is slower
  // than the producer by construction, however slow the machine (a sanitizer build renders a
  // frame in 60 ms or more).
  test::RigOptions o;
  o.width = o.height = 512;
  o.dwell_ns = 50;
  o.control_queue_depth = 2;
  // Bounded kernel buffers on both ends, so what waits is in the drop-oldest queue.
  o.control_send_buffer_bytes = 256 * 1024;
  LoopbackRig rig(o);
  client::ClientOptions co;
  co.session.socket_receive_buffer_bytes = 256 * 1024;
  auto c = rig.client(co);
  std::mutex m;
  std::vector<std::pair<std::uint64_t, std::uint64_t>>
      seen;  // (received, newest at the control server)
  const auto newest_sequence = [&]() -> std::uint64_t {
    auto newest = rig.control_server()->link().latest();
    return newest ? newest->header.sequence : 0;
  };
  std::atomic<std::size_t> count{0};
  REQUIRE_FALSE(c->subscribe(
      [&](const core::FramePtr& f) {
        const std::uint64_t newest = newest_sequence();
        {
          std::lock_guard lk(m);
          seen.emplace_back(f->header.sequence, newest);
        }
        ++count;
        const auto t0 = std::chrono::steady_clock::now();
        std::this_thread::sleep_for(100ms);
        while (newest_sequence() < newest + 5 && std::chrono::steady_clock::now() - t0 < 2000ms)
          std::this_thread::sleep_for(5ms);
      },
      2));
  REQUIRE(LoopbackRig::eventually([&] { return count.load() >= 20; }, 60000ms));
  REQUIRE_FALSE(c->unsubscribe());
  std::lock_guard lk(m);
  REQUIRE(seen.size() >= 10);
  for (std::size_t i = 1; i < seen.size(); ++i) CHECK(seen[i].first > seen[i - 1].first);
  // Lag (frames behind the newest) stays bounded by the queues and socket buffers instead of
  // growing with time as it would without dropping.
  for (std::size_t i = 0; i < seen.size(); ++i)
    UNSCOPED_INFO(seen[i].first << " newest " << seen[i].second);
  // Each lag sample is taken when the callback starts. With dropping it swings between about 20
  // and 37 frames (measured, unloaded) as the queues ahead of the callback refill, and one
  // scheduling stall of a loaded machine (200 ms is 15 frames) shows in one sample. So compare
  // medians: the second quarter (the queues have filled) against the last. Without dropping the
  // lag grows by about 7 frames per callback, so the last quarter's median would be some 40
  // frames above the second's.
  const auto median_lag = [&](std::size_t begin, std::size_t end) {
    std::vector<double> lags;
    for (std::size_t i = begin; i < end; ++i)
      lags.push_back(static_cast<double>(seen[i].second - seen[i].first));
    std::nth_element(lags.begin(), lags.begin() + static_cast<std::ptrdiff_t>(lags.size() / 2),
                     lags.end());
    return lags[lags.size() / 2];
  };
  // The producer really outran the subscriber (else nothing here would need dropping).
  const double produced = static_cast<double>(seen.back().second - seen.front().second);
  CHECK(produced > 3.0 * static_cast<double>(seen.size()));
  const std::size_t quarter = seen.size() / 4;
  const double filled = median_lag(quarter, 2 * quarter);
  const double late = median_lag(seen.size() - quarter, seen.size());
  CHECK(late < 40);
  CHECK(late <= filled + 15);
  auto st = c->status();
  REQUIRE(st.ok());
  CHECK(st->frames_dropped() > 0);
  CHECK(c->sequence_gaps() > 0);
}

namespace {
/// A scanner whose frames are a known function of their sequence number, so a receiver can check
/// every pixel: value(x, y, seq) = (x + 3y + 7 (seq mod 2)) mod 2^16. The two images are made
/// once, so frames are offered at `period` however loaded the machine is (as fast as a real
/// scan generator streams, and faster than the receiving side can afford page-faulting).
class PatternScanController final : public experiments::PlaybackScanController {
 public:
  PatternScanController(int w, int h, std::chrono::milliseconds period)
      : PlaybackScanController("pattern", period) {
    for (int k = 0; k < 2; ++k) {
      images_[k].create(h, w, CV_16UC1);
      for (int y = 0; y < h; ++y) {
        auto* row = images_[k].ptr<std::uint16_t>(y);
        for (int x = 0; x < w; ++x) row[x] = value(x, y, static_cast<std::uint64_t>(k));
      }
    }
  }
  static std::uint16_t value(int x, int y, std::uint64_t seq) {
    return static_cast<std::uint16_t>(x + 3 * y + 7 * static_cast<int>(seq % 2));
  }

 private:
  std::shared_ptr<core::Frame> frame(std::uint64_t seq) override {
    auto f = std::make_shared<core::Frame>();
    f->header.width = images_[0].cols;
    f->header.height = images_[0].rows;
    f->header.bit_depth = 16;
    f->image = images_[seq % 2];
    return f;
  }

  cv::Mat images_[2];
};
}  // namespace

TEST_CASE("4096x4096 16-bit frames stream intact from the image server through the control server",
          "[integration]") {
  // 33.6 MB messages on both hops (they once stalled on the control server -> client hop until
  // the 10 s write timeout closed the session). Every pixel of every frame that arrives is checked.
  image_server::ImageServerOptions io;
  io.listen = {"127.0.0.1", 0};
  io.shutdown_deadline = 500ms;
  image_server::Backend be;
  be.scan = std::make_unique<PatternScanController>(4096, 4096, 100ms);
  image_server::ImageServer image(io, std::move(be));
  auto ip = image.start();
  REQUIRE(ip.ok());
  control_server::ControlServerOptions co;
  co.listen = {"127.0.0.1", 0};
  co.link.image_server = {"127.0.0.1", *ip};
  co.shutdown_deadline = 500ms;
  control_server::ControlServer control(co, tasks::make_task_service);
  auto cp = control.start();
  REQUIRE(cp.ok());
  client::Client c;
  REQUIRE_FALSE(c.connect("127.0.0.1", *cp));
  auto q = std::make_shared<core::FrameQueue>(2, core::QueuePolicy::drop_oldest);
  REQUIRE_FALSE(c.subscribe(q, 2));
  std::uint64_t last = 0;
  for (int i = 0; i < 4; ++i) {
    auto f = q->pop(15000ms);
    REQUIRE(f);  // a relay that stalls on big writes ends here
    const auto& fr = **f;
    CHECK(fr.header.sequence > last);
    last = fr.header.sequence;
    REQUIRE(fr.header.width == 4096);
    REQUIRE(fr.header.height == 4096);
    REQUIRE(fr.header.bit_depth == 16);
    REQUIRE(fr.image.type() == CV_16UC1);
    REQUIRE(fr.image.rows == 4096);
    REQUIRE(fr.image.cols == 4096);
    std::size_t wrong = 0;
    for (int y = 0; y < 4096; ++y) {
      const auto* row = fr.image.ptr<std::uint16_t>(y);
      for (int x = 0; x < 4096; ++x) wrong += row[x] != PatternScanController::value(x, y, last);
    }
    INFO("frame " << last);
    CHECK(wrong == 0);
  }
  auto st = c.status();
  REQUIRE(st.ok());
  CHECK(st->image_server_connected());
  c.close();
  control.stop();
  image.stop();
}

namespace {
/// Cycles through fixed 16-bit images (image k: value x + 3 y + 7 k), one every `period`,
/// stamping scan_end_ns with the wall clock so receivers can measure delivery latency.
class CyclingScanController final : public experiments::PlaybackScanController {
 public:
  CyclingScanController(std::vector<cv::Size> sizes, std::chrono::milliseconds period)
      : PlaybackScanController("cycling", period) {
    for (std::size_t k = 0; k < sizes.size(); ++k) {
      cv::Mat m(sizes[k], CV_16UC1);
      for (int y = 0; y < m.rows; ++y) {
        auto* row = m.ptr<std::uint16_t>(y);
        for (int x = 0; x < m.cols; ++x) row[x] = value(x, y, k);
      }
      images_.push_back(m);
    }
  }
  static std::uint16_t value(int x, int y, std::size_t k) {
    return static_cast<std::uint16_t>(x + 3 * y + 7 * k);
  }
  std::size_t image_of(std::uint64_t seq) const { return (seq - 1) % images_.size(); }

 private:
  std::shared_ptr<core::Frame> frame(std::uint64_t seq) override {
    auto f = std::make_shared<core::Frame>();
    f->image = images_[image_of(seq)];
    f->header.width = f->image.cols;
    f->header.height = f->image.rows;
    f->header.bit_depth = 16;
    f->header.scan_start_ns = f->header.scan_end_ns = wall_ns();
    return f;
  }

  std::vector<cv::Mat> images_;
};

std::size_t wrong_pixels(const core::Frame& f, std::size_t k) {
  std::size_t wrong = 0;
  for (int y = 0; y < f.image.rows; ++y) {
    const auto* row = f.image.ptr<std::uint16_t>(y);
    for (int x = 0; x < f.image.cols; ++x) wrong += row[x] != CyclingScanController::value(x, y, k);
  }
  return wrong;
}

double median(std::vector<double> v) {
  if (v.empty()) return -1;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

/// Both daemons around a CyclingScanController, every hop limited to `max_message_bytes`.
struct BlockRig {
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t control_port = 0, image_port = 0;
  BlockRig(std::vector<cv::Size> sizes, std::chrono::milliseconds period,
           std::size_t max_message_bytes) {
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.shutdown_deadline = 500ms;
    io.session.max_message_bytes = max_message_bytes;
    image_server::Backend be;
    be.scan = std::make_unique<CyclingScanController>(std::move(sizes), period);
    image = std::make_unique<image_server::ImageServer>(io, std::move(be));
    auto ip = image->start();
    REQUIRE(ip.ok());
    image_port = *ip;
    control_server::ControlServerOptions co;
    co.listen = {"127.0.0.1", 0};
    co.link.image_server = {"127.0.0.1", *ip};
    co.shutdown_deadline = 500ms;
    co.session.max_message_bytes = co.link.session.max_message_bytes = max_message_bytes;
    control = std::make_unique<control_server::ControlServer>(co, tasks::make_task_service);
    auto cp = control->start();
    REQUIRE(cp.ok());
    control_port = *cp;
  }
  ~BlockRig() {
    control->stop();
    image->stop();
  }
  std::unique_ptr<client::Client> client(std::size_t max_message_bytes) {
    client::ClientOptions o;
    o.session.max_message_bytes = max_message_bytes;
    auto c = std::make_unique<client::Client>(o);
    REQUIRE_FALSE(c->connect("127.0.0.1", control_port));
    return c;
  }
};
}  // namespace

// 32 MiB frames over an 8 MiB message limit: blocks on both hops, reassembled by the control
// server (which forwards them in blocks to its own subscribers) and by the client.
TEST_CASE("frames over the message limit arrive whole through both daemons, by stream and by grab",
          "[integration]") {
  constexpr std::size_t kLimit = 8u << 20;
  BlockRig rig({{4096, 4096}, {256, 256}}, 150ms, kLimit);
  auto big = rig.client(kLimit);
  auto small = rig.client(kLimit);
  struct Arrival {
    core::FramePtr f;
    double latency_ms;
  };
  std::mutex m;
  std::vector<Arrival> at_big, at_small;
  auto recorder = [&](std::vector<Arrival>& into) {
    return [&m, &into](const core::FramePtr& f) {
      const double ms = (wall_ns() - f->header.scan_end_ns) * 1e-6;
      std::lock_guard lk(m);
      into.push_back({f, ms});
    };
  };
  REQUIRE_FALSE(big->subscribe(recorder(at_big), 2));
  // This subscriber wants frames of at most 1 MiB: the 32 MiB ones never travel to it.
  REQUIRE_FALSE(small->subscribe(recorder(at_small), 2, 1, 1u << 20));
  // Replies to requests do not wait for a whole large frame on the same connection.
  std::vector<double> status_ms;
  for (int i = 0; i < 20; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    auto st = big->status();
    REQUIRE(st.ok());
    status_ms.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    std::this_thread::sleep_for(50ms);
  }
  REQUIRE(LoopbackRig::eventually(
      [&] {
        std::lock_guard lk(m);
        return std::count_if(at_big.begin(), at_big.end(),
                             [](auto& a) { return a.f->image.cols == 4096; }) >= 4 &&
               at_small.size() >= 4;
      },
      20000ms));
  auto g = big->grab(true, 10000ms);  // a grab answered with blocks, reassembled for the reply
  REQUIRE(g.ok());
  big->unsubscribe();
  small->unsubscribe();
  std::lock_guard lk(m);
  std::vector<double> big_lat, small_on_big, small_on_small;
  for (const auto& a : at_big) {
    const std::size_t k = a.f->image.cols == 4096 ? 0 : 1;
    INFO("frame " << a.f->header.sequence);
    REQUIRE(a.f->image.type() == CV_16UC1);
    CHECK(wrong_pixels(*a.f, k) == 0);
    (k == 0 ? big_lat : small_on_big).push_back(a.latency_ms);
  }
  for (const auto& a : at_small) {
    CHECK(a.f->image.cols == 256);
    CHECK(wrong_pixels(*a.f, 1) == 0);
    small_on_small.push_back(a.latency_ms);
  }
  const std::size_t gk = (*g)->image.cols == 4096 ? 0 : 1;
  CHECK(wrong_pixels(**g, gk) == 0);
  WARN("32 MiB frames over an 8 MiB limit: scan to client "
       << median(big_lat) << " ms median; 256x256 frames " << median(small_on_big)
       << " ms on the all-frames subscriber, " << median(small_on_small)
       << " ms on the small-frames one; status round trip " << median(status_ms) << " ms median, "
       << *std::max_element(status_ms.begin(), status_ms.end()) << " ms max");
}

TEST_CASE("malformed and oversized input never takes either daemon down", "[integration]") {
  LoopbackRig rig;
  for (std::uint16_t port : {rig.image_port(), rig.control_port()}) {
    {
      test::RawSocket s(port);
      REQUIRE(s.hello());
      std::string p(4, '\0');
      net::put_length_prefix(0xfffffff0u, p.data());
      s.write(p);
      auto r = s.receive();
      REQUIRE(r);
      CHECK(r->status().code() == v1::PROTOCOL_ERROR);
      CHECK(s.closed_by_peer());
    }
    {
      test::RawSocket s(port);
      s.write(std::string(64, '\xff'));
      CHECK(s.closed_by_peer());
    }
    {
      test::RawSocket s(port);
      REQUIRE(s.hello());
      net::Envelope e;
      e.set_request_id(3);
      e.mutable_set_param()->set_name("magnification");
      e.mutable_set_param()->mutable_value()->set_text("lots");
      s.send(e);
      auto r = s.receive();
      REQUIRE(r);
      CHECK(r->status().code() == v1::INVALID_ARGUMENT);
      CHECK_THAT(r->status().reason(), Catch::Contains("'lots' is not a number"));
    }
  }
  auto c = rig.client();
  auto f = c->grab(true, 3000ms);
  REQUIRE(f.ok());
}

TEST_CASE("without authentication both daemons serve loopback clients only and tell others why",
          "[integration][auth]") {
  LoopbackRig rig;  // no [auth]: protected mode
  const auto remote = test::own_non_loopback_address();
  if (!remote) {
    WARN(
        "this machine has no non-loopback IPv4 address to connect from; the refusal is not "
        "exercised");
    return;
  }
  for (std::uint16_t port : {rig.image_port(), rig.control_port()}) {
    CAPTURE(port, *remote);
    test::RawSocket outsider(port, *remote);
    auto r = outsider.hello();
    REQUIRE(r);
    REQUIRE(r->body_case() == net::Envelope::kStatus);
    CHECK(r->status().code() == v1::FAILED_PRECONDITION);
    CHECK_THAT(r->status().reason(), Catch::Contains("protected mode") &&
                                         Catch::Contains("loopback") &&
                                         Catch::Contains("[auth] credentials"));
    CHECK(outsider.closed_by_peer());
    // Another loopback address is still this machine.
    test::RawSocket local(port, "127.0.0.2");
    auto h = local.hello();
    REQUIRE(h);
    CHECK(h->body_case() == net::Envelope::kHello);
  }
  auto c = rig.client();
  CHECK(c->grab(true, 3000ms).ok());
}

TEST_CASE(
    "without authentication a daemon refuses a non-loopback listen address unless "
    "--insecure-no-auth",
    "[integration][auth]") {
  image_server::ImageServerOptions io;
  io.listen = {"0.0.0.0", 0};
  io.initial_params = {{"width", 64}, {"height", 64}, {"dwell_ns", 100}};
  io.shutdown_deadline = 500ms;
  {
    image_server::ImageServer image(io, image_server::make_backend(io.backend));
    auto p = image.start();
    REQUIRE_FALSE(p);
    CHECK(p.error().code == core::make_error_code(core::Errc::failed_precondition));
    CHECK_THAT(p.error().message(),
               Catch::Contains("refusing to listen on 0.0.0.0:0 without authentication") &&
                   Catch::Contains("--insecure-no-auth") && Catch::Contains("[auth] credentials"));
  }
  control_server::ControlServerOptions co;
  co.listen = {"0.0.0.0", 0};
  co.shutdown_deadline = 500ms;
  {
    control_server::ControlServer control(co, tasks::make_task_service);
    auto p = control.start();
    REQUIRE_FALSE(p);
    CHECK_THAT(p.error().message(), Catch::Contains("--insecure-no-auth"));
  }
  // The explicit flag: anyone who reaches the port is served.
  io.insecure_no_auth = true;
  image_server::ImageServer image(io, image_server::make_backend(io.backend));
  auto p = image.start();
  REQUIRE(p);
  if (const auto remote = test::own_non_loopback_address()) {
    test::RawSocket outsider(*p, *remote);
    auto h = outsider.hello();
    REQUIRE(h);
    CHECK(h->body_case() == net::Envelope::kHello);
  }
  image.stop();
}
