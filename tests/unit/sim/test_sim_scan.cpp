// Scan geometry against ground truth: the scan step (sub-sampled raster) and the settings a frame
// carries when a command arrives while it is being scanned.
#include <catch2/catch.hpp>

#include <atomic>
#include <chrono>
#include <cmath>
#include <map>
#include <string>
#include <thread>
#include <vector>

#include "semservo/sim/sim_scan_controller.hpp"
#include "sim_test_util.hpp"

using namespace semservo;
using simtest::quiet;

namespace {

core::FramePtr grab(sim::World& w) {
  auto r = w.acquire();
  if (!r) throw std::runtime_error(r.error().message());
  return *r;
}

struct Similarity {
  double corr = 0, mean_ratio = 0;
  cv::Point2d shift;
};

/// How alike two renders of the same field are: correlation after a 1-px blur (detail finer
/// than a pixel is point-sampled differently), mean ratio and sub-pixel shift.
Similarity compare(const cv::Mat& a, const cv::Mat& b) {
  cv::Mat fa, fb;
  cv::GaussianBlur(simtest::to_float(a), fa, cv::Size(0, 0), 1.0);
  cv::GaussianBlur(simtest::to_float(b), fb, cv::Size(0, 0), 1.0);
  cv::Scalar ma, sa, mb, sb;
  cv::meanStdDev(fa, ma, sa);
  cv::meanStdDev(fb, mb, sb);
  Similarity s;
  s.corr = cv::mean((fa - ma[0]).mul(fb - mb[0]))[0] / (sa[0] * sb[0]);
  s.mean_ratio = mb[0] / ma[0];
  s.shift = simtest::shift_between(a, b);
  return s;
}

/// The full-resolution frame read where a scan step k puts the beam: the centre of each k x k
/// cell of `area` (raster k i + (k - 1) / 2 from its corner; between raster pixels for even k,
/// read bilinearly).
cv::Mat at_cell_centres(const cv::Mat& full, const cv::Rect& area, int k, cv::Size out) {
  cv::Mat map_x(out, CV_32F), map_y(out, CV_32F);
  for (int j = 0; j < out.height; ++j)
    for (int i = 0; i < out.width; ++i) {
      map_x.at<float>(j, i) = static_cast<float>(area.x + k * i + 0.5 * (k - 1));
      map_y.at<float>(j, i) = static_cast<float>(area.y + k * j + 0.5 * (k - 1));
    }
  cv::Mat sampled;
  cv::remap(simtest::to_float(full), sampled, map_x, map_y, cv::INTER_LINEAR,
            cv::BORDER_REFLECT_101);
  return sampled;
}

/// Pearson correlation of two images of the same size, without smoothing.
double correlation(const cv::Mat& a, const cv::Mat& b) {
  const cv::Mat fa = simtest::to_float(a), fb = simtest::to_float(b);
  cv::Scalar ma, sa, mb, sb;
  cv::meanStdDev(fa, ma, sa);
  cv::meanStdDev(fb, mb, sb);
  return cv::mean((fa - ma[0]).mul(fb - mb[0]))[0] / (sa[0] * sb[0]);
}

}  // namespace

TEST_CASE("scan step samples the same field at k times the pixel size in the eq. 2.2 time",
          "[unit][sim]") {
  struct Case {
    const char* specimen;
    double mag;
    int step, x, y, w, h;  // reduced area in raster pixels (w = 0: full frame)
  };
  const Case c = GENERATE(
      Case{"chessboard", 1000, 4, 0, 0, 0, 0}, Case{"gold_on_carbon", 10000, 2, 0, 0, 0, 0},
      Case{"microparts", 1000, 4, 0, 0, 0, 0}, Case{"chessboard", 1000, 3, 30, 60, 450, 420},
      Case{"microparts", 500, 8, 64, 128, 384, 256});
  auto cfg = quiet(c.specimen);
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  cfg.bit_depth = 16;
  sim::World full(cfg), stepped(cfg), coarse(cfg);
  for (sim::World* w : {&full, &stepped, &coarse}) {
    REQUIRE_FALSE(w->set_param("magnification", c.mag));
    REQUIRE_FALSE(w->set_param("contrast", 30));
    REQUIRE_FALSE(w->set_param("dwell_ns", 500));
  }
  if (c.w > 0) {
    REQUIRE_FALSE(stepped.set_param("scan_x", c.x));
    REQUIRE_FALSE(stepped.set_param("scan_y", c.y));
    REQUIRE_FALSE(stepped.set_param("scan_w", c.w));
    REQUIRE_FALSE(stepped.set_param("scan_h", c.h));
  }
  REQUIRE_FALSE(stepped.set_param("scan_step", c.step));
  CHECK(stepped.get_param("scan_step").value() == c.step);
  const auto ff = grab(full);
  const auto t0 = stepped.now_ns();
  const auto fs = grab(stepped);
  const auto& h = fs->header;
  INFO(c.specimen << " at " << c.mag << "x, step " << c.step << ", area " << c.w << "x" << c.h);

  // Size: the area in samples of k raster pixels; pixel size k times the raster pixel.
  const int area_w = c.w > 0 ? c.w : 512, area_h = c.h > 0 ? c.h : 512;
  const int n = (area_w + c.step - 1) / c.step, m = (area_h + c.step - 1) / c.step;
  REQUIRE(fs->image.cols == n);
  REQUIRE(fs->image.rows == m);
  CHECK(h.width == n);
  CHECK(h.height == m);
  const double raster_nm = 212.3e6 / c.mag / 1000.0;  // 512 px wide
  CHECK(h.pixel_size_nm == Approx(c.step * raster_nm).epsilon(1e-12));
  CHECK(ff->header.pixel_size_nm == Approx(raster_nm).epsilon(1e-12));
  const sim::Truth t = stepped.truth();
  CHECK(t.pixel_size_nm == Approx(h.pixel_size_nm).epsilon(1e-12));
  const cv::Mat hm = stepped.true_height_map_um();
  CHECK(hm.cols == n);
  CHECK(hm.rows == m);

  // Frame time, thesis eq. 2.2 over the samples actually scanned: T = M N t_D + (M - 1) t_ld.
  const double t_ld = cfg.line_dead_ns;
  const double t_expected = double(m) * n * 500 + (m - 1) * t_ld;
  CHECK(h.scan_end_ns - h.scan_start_ns == Approx(t_expected).margin(1));
  CHECK(stepped.now_ns() - t0 == Approx(t_expected).margin(1));
  const double t_full = 512.0 * 512 * 500 + 511 * t_ld;
  CHECK(ff->header.scan_end_ns - ff->header.scan_start_ns == Approx(t_full).margin(1));

  // Image: the same probe at every k-th raster position undersamples the raster, so the frame
  // is the full-resolution frame read at the centres of the k x k cells.
  const cv::Rect area(c.x, c.y, n * c.step, m * c.step);
  const cv::Mat sampled = at_cell_centres(ff->image, area, c.step, cv::Size(n, m));
  const double corr = correlation(sampled, fs->image);
  const double mean_ratio = cv::mean(fs->image)[0] / cv::mean(sampled)[0];
  const double max_diff = cv::norm(sampled, simtest::to_float(fs->image), cv::NORM_INF);
  INFO("vs the sampled full frame: correlation " << corr << ", mean ratio " << mean_ratio
                                                 << ", largest difference " << max_diff);
  CHECK(corr > 0.999);
  CHECK(mean_ratio == Approx(1).epsilon(0.002));
  // The same field: like pixels, like brightness, no offset.
  auto same_field = [](const Similarity& sim) {
    CHECK(sim.corr > 0.9);
    CHECK(sim.mean_ratio == Approx(1).epsilon(0.03));
    CHECK(std::abs(sim.shift.x) < 0.15);
    CHECK(std::abs(sim.shift.y) < 0.15);
  };
  // It shows the field of the full frame binned k x k, without an offset.
  cv::Mat binned;
  cv::resize(simtest::to_float(ff->image(area)), binned, cv::Size(n, m), 0, 0, cv::INTER_AREA);
  const Similarity s = compare(binned, fs->image);
  INFO("vs the binned full frame: correlation " << s.corr << ", mean ratio " << s.mean_ratio
                                                << ", shift " << s.shift);
  same_field(s);

  // The raster k times coarser (where k divides the frame and the area) has the same pixel
  // size, frame time and field. Its frame is rendered alias-free at its own pixel size, while
  // the stepped frame point-samples the finer raster, so only the field is compared.
  if (512 % c.step == 0 && c.x % c.step == 0 && c.y % c.step == 0 && c.w % c.step == 0 &&
      c.h % c.step == 0) {
    REQUIRE_FALSE(coarse.set_param("width", 512 / c.step));
    REQUIRE_FALSE(coarse.set_param("height", 512 / c.step));
    if (c.w > 0) {
      REQUIRE_FALSE(coarse.set_param("scan_x", c.x / c.step));
      REQUIRE_FALSE(coarse.set_param("scan_y", c.y / c.step));
      REQUIRE_FALSE(coarse.set_param("scan_w", c.w / c.step));
      REQUIRE_FALSE(coarse.set_param("scan_h", c.h / c.step));
    }
    const auto fc = grab(coarse);
    CHECK(fc->header.pixel_size_nm == Approx(h.pixel_size_nm).epsilon(1e-12));
    CHECK(fc->header.scan_end_ns - fc->header.scan_start_ns == h.scan_end_ns - h.scan_start_ns);
    REQUIRE(fc->image.size() == fs->image.size());
    const Similarity sc = compare(fc->image, fs->image);
    INFO("vs the coarser raster: correlation " << sc.corr << ", mean ratio " << sc.mean_ratio
                                               << ", shift " << sc.shift);
    same_field(sc);
  }
}

TEST_CASE("scan step is refused outside 1..256 or when not whole, changing nothing",
          "[unit][sim]") {
  auto w = std::make_shared<sim::World>(quiet("chessboard"));
  sim::SimScanController sc(w);
  const auto gen = sc.settings_generation();
  for (double v : {0.0, -1.0, 257.0, 2.5, std::nan("")}) {
    const auto st = sc.set("scan_step", v);
    INFO(v);
    REQUIRE(st);
    CHECK(st.message().find("scan_step") != std::string::npos);
  }
  CHECK(sc.get("scan_step").value() == 1);
  CHECK(sc.settings_generation() == gen);
  // The largest step still scans one sample.
  REQUIRE_FALSE(sc.set("scan_step", 256));
  const auto f = sc.acquire();
  REQUIRE(f);
  CHECK((*f)->image.cols == 2);
  CHECK((*f)->image.rows == 2);
}

TEST_CASE("a command issued mid-scan does not mark that frame as taken after it", "[unit][sim]") {
  auto cfg = quiet("chessboard");
  cfg.real_time = true;
  cfg.shot_noise = false;
  cfg.detector_noise = 0;
  sim::World w(cfg);
  REQUIRE_FALSE(w.set_param("width", 256));
  REQUIRE_FALSE(w.set_param("height", 256));
  REQUIRE_FALSE(w.set_param("dwell_ns", 8000));  // T = 256^2 x 8 us + 255 x 0.44 ms = 0.64 s
  const int f0 = static_cast<int>(w.get_param("focus_step").value());
  auto wall_ns = [] {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
  };
  constexpr std::int64_t kMarginNs = 30'000'000;
  bool checked = false;
  // A loaded machine may start the scanning thread late; retry until the command lands inside
  // a scan (checked afterwards on the frame's own times).
  for (int attempt = 0; attempt < 4 && !checked; ++attempt) {
    const int f_old = static_cast<int>(w.get_param("focus_step").value());
    const int f_new = f_old == f0 ? f0 + 60 : f0;
    std::atomic<bool> done{false};
    core::FramePtr during;
    const std::int64_t t_launch = w.now_ns();
    std::thread scan([&] {
      auto r = w.acquire();
      if (r) during = *r;
      done = true;
    });
    while (!done && w.now_ns() < t_launch + 250'000'000)
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    const std::int64_t t_set = wall_ns();
    const bool in_flight = !done;
    const auto st = w.set_param("focus_step", f_new);
    const std::uint64_t effective = w.next_sequence(), gen = w.settings_generation();
    scan.join();
    REQUIRE_FALSE(st);
    REQUIRE(during);
    const auto& h = during->header;
    if (!in_flight || t_set < h.scan_start_ns + kMarginNs || t_set > h.scan_end_ns - kMarginNs)
      continue;
    INFO("command " << (t_set - h.scan_start_ns) * 1e-6 << " ms into a "
                    << (h.scan_end_ns - h.scan_start_ns) * 1e-6 << " ms scan");
    // The frame in flight carries the settings it was scanned with ...
    CHECK(h.sequence < effective);
    CHECK(h.settings_generation < gen);
    CHECK(h.focus_step == f_old);
    // ... and the first frame the command applies to is the next one, which shows it.
    const auto next = grab(w);
    CHECK(next->header.sequence == effective);
    CHECK(next->header.settings_generation == gen);
    CHECK(next->header.focus_step == f_new);
    const double nv_during = simtest::normalized_variance(simtest::to_float(during->image));
    const double nv_next = simtest::normalized_variance(simtest::to_float(next->image));
    INFO("sharpness during " << nv_during << ", next " << nv_next);
    if (f_new == f0)
      CHECK(nv_next > 2 * nv_during);  // refocused: the frame in flight was still defocused
    else
      CHECK(nv_during > 2 * nv_next);  // defocused: the frame in flight was still sharp
    checked = true;
  }
  REQUIRE(checked);
  w.interrupt();
}

// A coarser scan step with the same probe undersamples the raster: each sample is one probe
// footprint at the centre of its k x k cell, not the cell's average. So the stepped frame is the
// full-resolution frame read at those centres (raster k i + (k - 1) / 2, between raster pixels
// for even k), and gold particles smaller than a frame pixel are hit or missed: the frame keeps
// the pixel variance of the full raster (k x k binning would average it away) and its mean.
TEST_CASE("gold on carbon at scan step 4 and 8 is the full raster sampled at the cell centres",
          "[unit][sim]") {
  for (const auto& [mag, step] : {std::pair{10000.0, 4}, std::pair{5000.0, 8}}) {
    auto cfg = quiet("gold_on_carbon");
    cfg.shot_noise = false;
    cfg.detector_noise = 0;
    cfg.bit_depth = 16;
    sim::World full(cfg), stepped(cfg);
    for (sim::World* w : {&full, &stepped}) {
      REQUIRE_FALSE(w->set_param("magnification", mag));
      REQUIRE_FALSE(w->set_param("contrast", 10));
    }
    REQUIRE_FALSE(stepped.set_param("scan_step", step));
    const auto ff = grab(full), fs = grab(stepped);
    REQUIRE(fs->image.cols == 512 / step);
    REQUIRE(fs->image.rows == 512 / step);
    for (const auto& f : {ff, fs}) {  // nothing clips, so means and spreads are the signal's
      double lo = 0, hi = 0;
      cv::minMaxLoc(f->image, &lo, &hi);
      REQUIRE(lo > 0);
      REQUIRE(hi < 65535);
    }
    // The full frame at the cell centres, and (for contrast) binned k x k.
    const cv::Mat sampled =
        at_cell_centres(ff->image, cv::Rect(0, 0, 512, 512), step, fs->image.size());
    cv::Mat binned;
    cv::resize(simtest::to_float(ff->image), binned, fs->image.size(), 0, 0, cv::INTER_AREA);
    cv::Scalar m_st, s_st, m_sa, s_sa, m_bi, s_bi;
    cv::meanStdDev(simtest::to_float(fs->image), m_st, s_st);
    cv::meanStdDev(sampled, m_sa, s_sa);
    cv::meanStdDev(binned, m_bi, s_bi);
    const double corr = correlation(sampled, fs->image);
    INFO(mag << "x, step " << step << ": correlation with the sampled full frame " << corr
             << ", mean ratio " << m_st[0] / m_sa[0] << ", std " << s_st[0] << " vs sampled "
             << s_sa[0] << " and binned " << s_bi[0]);
    CHECK(corr > 0.95);
    CHECK(m_st[0] / m_sa[0] == Approx(1).epsilon(0.01));
    // Texture: the spread of the sampled raster, well above that of the binned one.
    CHECK(s_st[0] / s_sa[0] == Approx(1).epsilon(0.05));
    CHECK(s_sa[0] > 1.1 * s_bi[0]);
  }
}

// Every imaging parameter a client can set is recorded in the header of the frame it applies to,
// at the value set (not the value converted for rendering, as stigmators are).
TEST_CASE("a frame's header carries every imaging parameter in force at its scan", "[unit][sim]") {
  auto cfg = quiet("chessboard");
  cfg.real_time = false;
  sim::World w(cfg);
  const std::vector<std::pair<const char*, double>> set = {{"magnification", 12000},
                                                           {"focus_step", 1300},
                                                           {"dwell_ns", 420},
                                                           {"width", 200},
                                                           {"height", 160},
                                                           {"scan_x", 8},
                                                           {"scan_y", 4},
                                                           {"scan_w", 120},
                                                           {"scan_h", 96},
                                                           {"scan_step", 2},
                                                           {"line_repeat", 2},
                                                           {"frame_repeat", 2},
                                                           {"scan_rotation_deg", 7},
                                                           {"brightness", 41},
                                                           {"contrast", 63},
                                                           {"beam_kv", 10},
                                                           {"probe_current_pa", 35},
                                                           {"aperture_um", 70},
                                                           {"stigmator_x", 12.5},
                                                           {"stigmator_y", -8},
                                                           {"beam_shift_x_um", 1.5},
                                                           {"beam_shift_y_um", -2.25}};
  for (const auto& [name, v] : set) REQUIRE_FALSE(w.set_param(name, v));
  auto f = grab(w);
  const auto& h = f->header;
  const std::map<std::string, double> in_header = {{"magnification", h.magnification},
                                                   {"focus_step", h.focus_step},
                                                   {"dwell_ns", h.dwell_ns},
                                                   {"width", h.raster_width},
                                                   {"height", h.raster_height},
                                                   {"scan_x", h.scan_x},
                                                   {"scan_y", h.scan_y},
                                                   {"scan_w", h.scan_w},
                                                   {"scan_h", h.scan_h},
                                                   {"scan_step", h.scan_step},
                                                   {"line_repeat", h.line_repeat},
                                                   {"frame_repeat", h.frame_repeat},
                                                   {"scan_rotation_deg", h.scan_rotation_deg},
                                                   {"brightness", h.brightness},
                                                   {"contrast", h.contrast},
                                                   {"beam_kv", h.beam_kv},
                                                   {"probe_current_pa", h.probe_current_pa},
                                                   {"aperture_um", h.aperture_um},
                                                   {"stigmator_x", h.stigmator_x},
                                                   {"stigmator_y", h.stigmator_y},
                                                   {"beam_shift_x_um", h.beam_shift_x_um},
                                                   {"beam_shift_y_um", h.beam_shift_y_um}};
  for (const auto& spec : hw::scan_param_specs()) {
    if (spec.name == "wd_mm") continue;  // set through the focus curve: checked below
    INFO(spec.name);
    REQUIRE(in_header.count(spec.name));
  }
  for (const auto& [name, v] : set) {
    INFO(name);
    CHECK(in_header.at(name) == Approx(v));
  }
  CHECK(h.wd_mm == Approx(w.get_param("wd_mm").value()));
  CHECK(h.width == 60);  // 120 raster px at step 2
  CHECK(h.height == 48);
}
