// Reproduces the thesis' image-quality experiments (tables 3.1, 3.2, 3.3, 4.2; figures 3.13,
// 3.16, 3.19, 4.5) on the simulator's gold-on-carbon sample and on the third-party Artimagen
// images, and writes markdown tables and PNG plots.
//
//   quality_experiments [--out DIR] [--artimagen DIR] [--only NAME[,NAME...]] [--quick]
//
// NAMEs: artimagen, median_bias, table_3_1, table_3_2, table_3_3, table_4_2, fig_3_13, fig_3_16,
// focus (figures 3.19 and 4.5), settling (figure 3.17). Output: DIR/quality_tables.md and
// DIR/quality_*.png.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/io/csv.hpp"
#include "semservo/io/plot.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/quality_monitor.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"

#ifndef SEMSERVO_SOURCE_DIR_DEFAULT
#define SEMSERVO_SOURCE_DIR_DEFAULT "."
#endif

namespace fs = std::filesystem;
using namespace semservo;
using io::LegendCorner;
using io::plot_palette;
using io::PlotOptions;
using io::PlotSeries;
using io::write_plot_png;

namespace {

const char* kCommand = "build/tools/experiments/quality_experiments --out docs/results";

// ------------------------------------------------------------------------------------------
// Small helpers

std::string f2(double v, int d = 2) {
  char b[64];
  std::snprintf(b, sizeof b, "%.*f", d, v);
  return b;
}

double std_of(const cv::Mat& m) {
  cv::Scalar mu, sd;
  cv::meanStdDev(m, mu, sd);
  return sd[0];
}

cv::Mat1f as_float(const cv::Mat& m) {
  cv::Mat1f f;
  m.convertTo(f, CV_32F);
  return f;
}

/// Image-domain SNR: std(clean) / std(noisy - clean), both as stored (quantised) images, the
/// definition Artimagen's truth.csv uses for snr_8bit_db.
double image_snr_db(const cv::Mat& clean, const cv::Mat& noisy) {
  const cv::Mat1f c = as_float(clean), n = as_float(noisy);
  return 20 * std::log10(std_of(c) / std_of(n - c));
}

/// Adds white Gaussian noise giving `snr_db` against the clean image, rounds to 8 bit.
cv::Mat add_gaussian_noise(const cv::Mat& clean8, double sigma, std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat1f noise(clean8.size());
  rng.fill(noise, cv::RNG::NORMAL, 0.0, sigma);
  cv::Mat out;
  cv::Mat1f(as_float(clean8) + noise).convertTo(out, CV_8U);
  return out;
}

double mse(const cv::Mat& a, const cv::Mat& b) {
  const cv::Mat1f d = as_float(a) - as_float(b);
  return cv::mean(d.mul(d))[0];
}

vision::SnrEstimate est(const cv::Mat& img, const std::string& method, int k = 5) {
  vision::SnrOptions o;
  o.method = method;
  o.median_kernel = k;
  return vision::estimate_snr(img, o);
}

/// Median wall time (ms) of `fn` over `runs` calls after one warm-up call.
double time_ms(const std::function<void()>& fn, int runs) {
  fn();
  std::vector<double> t;
  for (int i = 0; i < runs; ++i) {
    const auto a = std::chrono::steady_clock::now();
    fn();
    const auto b = std::chrono::steady_clock::now();
    t.push_back(std::chrono::duration<double, std::milli>(b - a).count());
  }
  std::nth_element(t.begin(), t.begin() + t.size() / 2, t.end());
  return t[t.size() / 2];
}

struct Report {
  std::ostringstream md;
  fs::path out;
  void section(const std::string& title, const std::string& what) {
    md << "\n## " << title << "\n\n"
       << what << "\n\nRegenerate: `" << kCommand << " --only " << current << "`\n\n";
  }
  std::string current;
};

// ------------------------------------------------------------------------------------------
// The simulated SEM: a noisy world and a noise-free twin at the same settings.

struct SimFrame {
  cv::Mat noisy, clean;
  sim::Truth truth;
  double clipped_fraction = 0;  ///< pixels of the clean twin at 0 or full scale
};

class SimRig {
 public:
  explicit SimRig(double magnification, std::uint64_t seed = 7) {
    noisy_ = make(true, seed);
    clean_ = make(false, seed);
    set("magnification", magnification);
    set("focus_step", std::round(noisy_->truth().best_focus_step));
    set("dwell_ns", 360);
    // Brightness/contrast as an operator would set them: the histogram inside the range (the
    // default 50/50 saturates the brightest grain edges, ~8 % of the pixels at 25,000x, which
    // clips the noise as well and breaks the additive model every estimator relies on).
    set("brightness", 35);
    set("contrast", 30);
  }
  void set(const std::string& name, double v) {
    for (auto* w : {noisy_.get(), clean_.get()}) {
      if (auto st = w->set_param(name, v)) {
        throw std::runtime_error("simulator refused " + name + " = " + std::to_string(v) + ": " +
                                 st.message());
      }
    }
  }
  double best_focus_step() const { return noisy_->truth().best_focus_step; }
  SimFrame grab() {
    SimFrame f;
    auto a = noisy_->acquire();
    auto b = clean_->acquire();
    if (!a || !b) throw std::runtime_error("simulator acquisition failed");
    f.noisy = (*a)->image;
    f.clean = (*b)->image;
    f.truth = noisy_->truth();
    const double full = f.clean.depth() == CV_8U ? 255 : 65535;
    f.clipped_fraction =
        double(cv::countNonZero(f.clean == 0) + cv::countNonZero(f.clean == full)) /
        double(f.clean.total());
    return f;
  }

 private:
  static std::shared_ptr<sim::World> make(bool noise, std::uint64_t seed) {
    sim::WorldConfig c;
    c.specimen = "gold_on_carbon";
    c.seed = seed;
    c.drift = "none";
    if (!noise) {
      c.shot_noise = false;
      c.detector_noise = 0;
    }
    return std::make_shared<sim::World>(c);
  }
  std::shared_ptr<sim::World> noisy_, clean_;
};

// ------------------------------------------------------------------------------------------
// Thesis reference numbers (printed in the thesis; shown beside ours, never used to compute).

struct ThesisRow {
  double known, c3, c5, c7;
};
const std::vector<ThesisRow> kThesisTable33 = {
    {10, 15.18, 12.35, 10.82}, {11, 15.45, 13.05, 11.43}, {12, 15.75, 12.81, 12.27},
    {13, 16.80, 13.75, 12.74}, {14, 16.51, 14.55, 13.88}, {15, 17.38, 15.33, 14.52},
    {16, 17.76, 16.16, 15.43}, {17, 18.17, 16.89, 16.23}, {18, 19.12, 18.01, 17.28},
    {19, 19.87, 19.07, 18.12}, {20, 20.88, 19.65, 19.06}, {21, 21.76, 20.70, 20.00},
    {22, 22.53, 21.41, 20.96}, {23, 23.45, 22.42, 21.73}, {24, 24.58, 23.30, 22.59},
    {25, 25.33, 24.26, 23.52}, {26, 26.24, 25.13, 24.48}, {27, 27.21, 26.05, 25.16},
    {28, 28.06, 27.03, 25.97}, {29, 28.99, 27.87, 26.72}, {30, 29.95, 28.74, 27.47},
};
const std::map<int, double> kThesisTable32 = {{3, 15.6},  {5, 17.2},  {7, 30.4},  {9, 31.3},
                                              {11, 34.5}, {13, 39.5}, {15, 46.9}, {17, 48.3}};
const std::map<std::string, double> kThesisTable42 = {{"normalized_variance", 0.7},
                                                      {"modified_laplacian", 16},
                                                      {"brenner", 15},
                                                      {"vollath_autocorrelation", 47},
                                                      {"std_correlation", 15},
                                                      {"wavelet1", 16},
                                                      {"wavelet2", 15}};

const ThesisRow* thesis_row(double known) {
  for (const auto& r : kThesisTable33) {
    if (std::abs(r.known - known) < 0.25) return &r;
  }
  return nullptr;
}

std::string err_pct(double comp, double known) {
  return f2(100.0 * std::abs(comp - known) / known, 2);
}

// ------------------------------------------------------------------------------------------
// Table 3.3 (known vs computed SNR) on a clean image with added noise of known level.

void known_vs_computed(Report& r, const cv::Mat& clean8, const std::string& label, double step_db) {
  const double s = std_of(as_float(clean8));
  r.md << "| known (dB) | 3x3 | err % | 5x5 | err % | 7x7 | err % | highpass | err dB | immerkaer "
          "| err dB | thesis 3x3 | thesis 5x5 | thesis 7x7 |\n"
       << "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
  double mae_hp = 0, mae_m5 = 0, mae_im = 0;
  int n = 0;
  for (double target = 10; target <= 30.001; target += step_db) {
    const cv::Mat noisy =
        add_gaussian_noise(clean8, s / std::pow(10.0, target / 20), 5000 + std::uint64_t(target));
    const double known = image_snr_db(clean8, noisy);
    const double m3 = est(noisy, "median", 3).snr_db, m5 = est(noisy, "median", 5).snr_db,
                 m7 = est(noisy, "median", 7).snr_db, hp = est(noisy, "highpass").snr_db,
                 im = est(noisy, "immerkaer").snr_db;
    const ThesisRow* t = thesis_row(target);
    r.md << "| " << f2(known) << " | " << f2(m3) << " | " << err_pct(m3, known) << " | " << f2(m5)
         << " | " << err_pct(m5, known) << " | " << f2(m7) << " | " << err_pct(m7, known) << " | "
         << f2(hp) << " | " << f2(hp - known, 2) << " | " << f2(im) << " | " << f2(im - known, 2)
         << " | " << (t ? f2(t->c3) : "") << " | " << (t ? f2(t->c5) : "") << " | "
         << (t ? f2(t->c7) : "") << " |\n";
    mae_hp += std::abs(hp - known);
    mae_m5 += std::abs(m5 - known);
    mae_im += std::abs(im - known);
    ++n;
  }
  r.md << "\n"
       << label << ": mean absolute error over 10-30 dB: highpass " << f2(mae_hp / n)
       << " dB, immerkaer " << f2(mae_im / n) << " dB, median 5x5 " << f2(mae_m5 / n) << " dB.\n";
  std::printf("  %s: MAE highpass %.3f dB, immerkaer %.3f, median5 %.3f\n", label.c_str(),
              mae_hp / n, mae_im / n, mae_m5 / n);
}

void run_table_3_3(Report& r, bool quick) {
  r.section("Table 3.3 on the simulator: known and computed SNR",
            "Simulator gold on carbon (noise-free twin frame, 512x512, 8-bit, 360 ns) with white "
            "Gaussian noise added at 10-30 dB and rounded to 8 bit. *known* is the achieved "
            "SNR std(clean)/std(noisy - clean) of the 8-bit images. 3x3/5x5/7x7: the thesis' "
            "median method; highpass: the default estimator; thesis columns: the thesis' "
            "table 3.3 (its own Artimagen image).");
  for (double mag : {25000.0, 10000.0}) {
    SimRig rig(mag);
    const SimFrame f = rig.grab();
    r.md << "\n### " << f2(mag, 0) << "x (pixel " << f2(f.truth.pixel_size_nm, 2)
         << " nm, probe FWHM " << f2(f.truth.probe_diameter_nm, 1)
         << " nm = " << f2(f.truth.probe_diameter_nm / f.truth.pixel_size_nm, 2) << " px, clipped "
         << f2(100 * f.clipped_fraction, 3) << " %)\n\n";
    known_vs_computed(r, f.clean, "simulator " + f2(mag, 0) + "x", quick ? 5.0 : 1.0);
  }
}

void run_artimagen(Report& r, const fs::path& dir) {
  r.section("Artimagen (NIST) SNR set: known and computed SNR",
            "Third-party images (`../shared/artimagen-dev/snr`, truth.csv column snr_8bit_db). "
            "Every estimator of `semservo analyze snr --method NAME`.");
  if (!fs::exists(dir / "truth.csv")) {
    r.md << "Artimagen images not found at `" << dir.string() << "`: skipped.\n";
    return;
  }
  const auto truth = io::read_csv(dir / "truth.csv");
  const auto col = [&](const std::string& name) { return truth.column(name); };
  const std::vector<std::string> methods = {"highpass", "highpass_slow_scan", "highpass_mad",
                                            "immerkaer", "acf_nn"};
  r.md << "| file | known (dB) | median 3x3 | median 5x5 | median 7x7 |";
  for (const auto& m : methods) r.md << " " << m << " |";
  r.md << " thesis 5x5 at this SNR |\n|---|---|---|---|---|";
  for (std::size_t i = 0; i < methods.size(); ++i) r.md << "---|";
  r.md << "---|\n";
  std::map<std::string, double> sum_abs;
  int n = 0;
  for (const auto& cells : truth.rows) {
    if (cells.size() < truth.header.size()) continue;
    const std::string file = cells[col("file")];
    const double known = std::stod(cells[col("snr_8bit_db")]);
    const cv::Mat img = cv::imread((dir / file).string(), cv::IMREAD_UNCHANGED);
    if (img.empty()) continue;
    r.md << "| " << file << " | " << f2(known);
    for (int k : {3, 5, 7}) {
      const double v = est(img, "median", k).snr_db;
      sum_abs["median " + std::to_string(k)] += std::abs(v - known);
      r.md << " | " << f2(v) << " (" << f2(v - known, 1) << ")";
    }
    for (const auto& m : methods) {
      const double v = est(img, m).snr_db;
      sum_abs[m] += std::abs(v - known);
      r.md << " | " << f2(v) << " (" << f2(v - known, 2) << ")";
    }
    const ThesisRow* t = thesis_row(std::round(known));
    r.md << " | " << (t ? f2(t->c5) : "") << " |\n";
    ++n;
  }
  r.md << "\nValues: computed SNR (error in dB). Mean absolute error over the " << n << " images:";
  for (const auto& [m, s] : sum_abs) r.md << " " << m << " " << f2(s / n) << " dB;";
  r.md << "\n";
  std::printf("  artimagen: MAE highpass %.3f dB, median5 %.3f dB\n", sum_abs["highpass"] / n,
              sum_abs["median 5"] / n);
}

// ------------------------------------------------------------------------------------------
// Why the median method is biased: the filter removes real fine structure.

/// Gold-on-carbon-like scene (grains of radius r_min..r_max px on a smooth background, 1 px
/// beam blur), 8-bit.
cv::Mat grain_scene8(int size, double r_min, double r_max, std::uint64_t seed) {
  cv::RNG rng(seed);
  cv::Mat1f img(size, size);
  for (int y = 0; y < size; ++y)
    for (int x = 0; x < size; ++x)
      img(y, x) = float(60 + 10 * std::sin(x * 0.013) * std::cos(y * 0.011));
  const double mean_r = 0.5 * (r_min + r_max);
  const int grains = int(0.35 * size * size / (M_PI * mean_r * mean_r));
  for (int i = 0; i < grains; ++i) {
    const cv::Point c(rng.uniform(0, size), rng.uniform(0, size));
    const int rad = int(std::lround(rng.uniform(r_min, r_max)));
    const float level = float(rng.uniform(120.0, 150.0));
    cv::circle(img, c, rad, cv::Scalar(level), cv::FILLED);
    cv::circle(img, c, rad, cv::Scalar(level + 40), 1);
  }
  cv::GaussianBlur(img, img, cv::Size(), 1.0);
  cv::Mat out;
  img.convertTo(out, CV_8U);
  return out;
}

void run_median_bias(Report& r) {
  r.section("Why the median method is biased: feature size and SNR",
            "Synthetic gold-on-carbon-like scenes, 512x512, grains of four sizes, 1 px beam "
            "blur, white Gaussian noise at 10, 20 and 30 dB. *removed* is the share of the "
            "clean image's variance that the median filter takes away from the clean image "
            "itself (MSE(median_k(clean), clean) / var(clean)); 10 log10(1/removed) is the "
            "highest SNR the median method can report on that scene, whatever the noise. Model: "
            "the difference image holds the noise plus the removed structure, so the method "
            "reads -10 log10(10^(-SNR/10) + removed); the model column is its error at 30 dB.");
  r.md << "| grain radius (px) | k | removed (% of var) | ceiling (dB) | median at 10 dB | at 20 "
          "dB | at 30 dB | model at 30 dB | highpass at 10 / 20 / 30 dB |\n"
          "|---|---|---|---|---|---|---|---|---|\n";
  const std::vector<std::pair<double, double>> sizes = {{2, 4}, {4, 9}, {9, 18}, {18, 36}};
  std::vector<PlotSeries> plot;
  int colour = 0;
  for (const auto& [lo, hi] : sizes) {
    const cv::Mat clean = grain_scene8(512, lo, hi, 900 + std::uint64_t(lo));
    const double s = std_of(as_float(clean));
    for (int k : {3, 5, 7}) {
      const double removed = mse(vision::median_filter(clean, k), clean) / (s * s);
      r.md << "| " << f2(lo, 0) << "-" << f2(hi, 0) << " | " << k << " | " << f2(100 * removed)
           << " | " << f2(10 * std::log10(1 / std::max(removed, 1e-12)), 1);
      std::string hp;
      PlotSeries ser;
      ser.markers = true;
      ser.label = "grains " + f2(lo, 0) + "-" + f2(hi, 0) + " px";
      ser.colour = plot_palette()[std::size_t(colour) % plot_palette().size()];
      for (double target : {10.0, 15.0, 20.0, 25.0, 30.0}) {
        const cv::Mat noisy = add_gaussian_noise(clean, s / std::pow(10.0, target / 20), 77);
        const double known = image_snr_db(clean, noisy);
        const double m = est(noisy, "median", k).snr_db;
        if (k == 5) {
          ser.x.push_back(known);
          ser.y.push_back(m - known);
        }
        if (target == 15.0 || target == 25.0) continue;
        r.md << " | " << f2(m - known, 2);
        if (target == 30.0) {
          const double model = -10 * std::log10(std::pow(10.0, -known / 10) + removed);
          r.md << " | " << f2(model - known, 2);
        }
        hp += (hp.empty() ? "" : " / ") + f2(est(noisy, "highpass").snr_db - known, 2);
      }
      r.md << " | " << hp << " |\n";
      if (k == 5) plot.push_back(ser);
    }
    ++colour;
  }
  r.md << "\nCells: error of the computed SNR in dB (computed - known).\n\n"
       << "![median 5x5 error vs SNR](quality_median_bias.png)\n";
  PlotOptions spec;
  spec.title = "Median 5x5 SNR error vs known SNR, by grain size";
  spec.x_label = "known SNR (dB)";
  spec.y_label = "computed - known (dB)";
  spec.legend = LegendCorner::lower_left;
  write_plot_png((r.out / "quality_median_bias.png").string(), plot, spec);
}

// ------------------------------------------------------------------------------------------
// Tables 3.1 and 3.2.

void run_table_3_1(Report& r) {
  r.section("Table 3.1: MSE between the original and the median-filtered noisy image",
            "Noise-free image plus white Gaussian noise of std 0.07 of full scale (17.85 grey "
            "levels), as in the thesis; MSE (grey levels squared, 8-bit) of the median-filtered "
            "noisy image against the noise-free one. Thesis: noisy image 110.30, 3x3 23.4 (the "
            "other entries of its table 3.1 are not legible in our copy).");
  SimRig rig(25000);
  const SimFrame f = rig.grab();
  std::vector<std::pair<std::string, cv::Mat>> images = {{"simulator 25000x", f.clean}};
  const fs::path clean_png = fs::path(SEMSERVO_SOURCE_DIR_DEFAULT) / ".." / "shared" /
                             "artimagen-dev" / "snr" / "clean.png";
  const cv::Mat art = cv::imread(clean_png.string(), cv::IMREAD_GRAYSCALE);
  if (!art.empty()) images.push_back({"Artimagen clean.png", art});
  r.md << "| filter | ";
  for (const auto& [name, _] : images) r.md << name << " MSE | ";
  r.md << "\n|---|";
  for (std::size_t i = 0; i < images.size(); ++i) r.md << "---|";
  r.md << "\n";
  std::vector<cv::Mat> noisy;
  for (const auto& [name, img] : images) noisy.push_back(add_gaussian_noise(img, 0.07 * 255, 31));
  r.md << "| none (noisy) |";
  for (std::size_t i = 0; i < images.size(); ++i)
    r.md << " " << f2(mse(noisy[i], images[i].second)) << " |";
  r.md << "\n";
  for (int k = 3; k <= 17; k += 2) {
    r.md << "| " << k << "x" << k << " |";
    for (std::size_t i = 0; i < images.size(); ++i) {
      r.md << " " << f2(mse(vision::median_filter(noisy[i], k), images[i].second)) << " |";
    }
    r.md << "\n";
  }
}

void run_table_3_2(Report& r, bool quick) {
  r.section("Table 3.2: processing time of the median SNR for each filter size",
            "One call of `estimate_snr(method = median, k)` on a 512x512 8-bit simulator frame "
            "(median filter, difference, both standard deviations), median of repeated runs, "
            "one thread (cv::setNumThreads(1)), on this machine (2 shared cores; other jobs "
            "were running). Thesis: its C++ with a fast sort, 2013 hardware.");
  SimRig rig(25000);
  const SimFrame f = rig.grab();
  const int runs = quick ? 5 : 25;
  r.md << "| filter | ours (ms) | thesis (ms) | 16-bit ours (ms) |\n|---|---|---|---|\n";
  cv::Mat f16;
  f.noisy.convertTo(f16, CV_16U, 257.0);
  for (int k = 3; k <= 17; k += 2) {
    const double t8 = time_ms([&] { est(f.noisy, "median", k); }, runs);
    const double t16 = time_ms([&] { est(f16, "median", k); }, std::max(3, runs / 5));
    r.md << "| " << k << "x" << k << " | " << f2(t8, 2) << " | " << f2(kThesisTable32.at(k), 1)
         << " | " << f2(t16, 1) << " |\n";
  }
  r.md << "\nOther estimators on the same frame (ms):";
  for (const auto& m : {"highpass", "highpass_slow_scan", "highpass_mad", "immerkaer", "acf_nn"}) {
    r.md << " " << m << " " << f2(time_ms([&] { est(f.noisy, m); }, runs), 2) << ";";
  }
  r.md << "\n";
}

void run_table_4_2(Report& r, bool quick) {
  r.section("Table 4.2: processing time of the sharpness functions",
            "One call of `sharpness(image, function)` on simulator gold-on-carbon frames, "
            "8-bit, median of repeated runs, one thread, on this machine (2 shared cores). "
            "Thesis: 512x512, 2013 hardware. The Google Benchmark figures are in "
            "docs/performance.md.");
  SimRig rig(25000);
  const SimFrame f512 = rig.grab();
  rig.set("width", 2048);
  rig.set("height", 2048);
  const SimFrame f2048 = rig.grab();
  const int runs = quick ? 5 : 25;
  r.md << "| function | 512x512 (ms) | 2048x2048 (ms) | thesis 512x512 (ms) |\n|---|---|---|---|\n";
  for (auto fn : vision::all_sharpness_functions()) {
    const double a = time_ms([&] { vision::sharpness(f512.noisy, fn); }, runs);
    const double b = time_ms([&] { vision::sharpness(f2048.noisy, fn); }, std::max(3, runs / 5));
    const auto it = kThesisTable42.find(std::string(vision::to_string(fn)));
    r.md << "| " << vision::to_string(fn) << " | " << f2(a, 3) << " | " << f2(b, 2) << " | "
         << (it == kThesisTable42.end() ? "" : f2(it->second, 1)) << " |\n";
  }
}

// ------------------------------------------------------------------------------------------
// Figures 3.13 and 3.16: SNR vs dwell time and vs magnification.

struct SweepPoint {
  double x;
  double truth_img, truth_sim, highpass, median5;
  double clipped;
};

void sweep_table(Report& r, const std::string& xname, const std::vector<SweepPoint>& pts) {
  r.md << "| " << xname
       << " | image SNR (dB) | simulator truth (dB) | highpass (dB) | error | median 5x5 (dB) "
          "| error | clipped % |\n|---|---|---|---|---|---|---|---|\n";
  double mae = 0, mae_m = 0;
  for (const auto& p : pts) {
    r.md << "| " << f2(p.x, 0) << " | " << f2(p.truth_img) << " | " << f2(p.truth_sim) << " | "
         << f2(p.highpass) << " | " << f2(p.highpass - p.truth_img) << " | " << f2(p.median5)
         << " | " << f2(p.median5 - p.truth_img) << " | " << f2(100 * p.clipped, 3) << " |\n";
    mae += std::abs(p.highpass - p.truth_img);
    mae_m += std::abs(p.median5 - p.truth_img);
  }
  r.md << "\nImage SNR: std(clean) / std(noisy - clean) from the simulator's noise-free twin "
          "frame (same settings, shot and detector noise off); simulator truth: its Truth::snr_db "
          "(the delivered frame against its own noise-free pixels, clipped and quantised alike). "
          "Mean absolute error vs image SNR: "
          "highpass "
       << f2(mae / pts.size()) << " dB, median 5x5 " << f2(mae_m / pts.size()) << " dB.\n";
}

void sweep_plot(Report& r, const std::string& file, const std::string& title,
                const std::string& xlabel, bool log_x, const std::vector<SweepPoint>& pts) {
  PlotSeries a{.label = "image SNR (truth)", .markers = true, .colour = plot_palette()[0]};
  PlotSeries b{.label = "highpass estimate", .markers = true, .colour = plot_palette()[1]};
  PlotSeries c{.label = "median 5x5 (thesis)", .markers = true, .colour = plot_palette()[2]};
  for (const auto& p : pts) {
    a.x.push_back(p.x), a.y.push_back(p.truth_img);
    b.x.push_back(p.x), b.y.push_back(p.highpass);
    c.x.push_back(p.x), c.y.push_back(p.median5);
  }
  PlotOptions spec;
  spec.title = title;
  spec.x_label = xlabel;
  spec.y_label = "SNR (dB)";
  spec.log_x = log_x;
  spec.legend = LegendCorner::lower_right;
  write_plot_png((r.out / file).string(), {a, b, c}, spec);
  r.md << "\n![" << title << "](" << file << ")\n";
}

SweepPoint measure(SimRig& rig, double x) {
  const SimFrame f = rig.grab();
  return {x,
          image_snr_db(f.clean, f.noisy),
          f.truth.snr_db,
          est(f.noisy, "highpass").snr_db,
          est(f.noisy, "median", 5).snr_db,
          f.clipped_fraction};
}

void run_fig_3_13(Report& r, bool quick) {
  r.section("Figure 3.13: SNR vs dwell time",
            "Simulator gold on carbon at 25,000x, 512x512, 8-bit, focused, dwell 100-11,500 ns "
            "(the thesis: 9 images at 25,000x, 720 and 11,500 ns shown).");
  SimRig rig(25000);
  std::vector<double> dwells = {100, 180, 360, 720, 1440, 2880, 5760, 8000, 11500};
  if (quick) dwells = {100, 720, 5760};
  std::vector<SweepPoint> pts;
  for (double d : dwells) {
    rig.set("dwell_ns", d);
    pts.push_back(measure(rig, d));
  }
  sweep_table(r, "dwell (ns)", pts);
  sweep_plot(r, "quality_fig_3_13_snr_vs_dwell.png", "SNR vs dwell time (gold on carbon, 25,000x)",
             "dwell time (ns, log scale)", true, pts);
}

void run_fig_3_16(Report& r, bool quick) {
  r.section("Figure 3.16: SNR vs magnification",
            "Simulator gold on carbon, 10,000x to 30,000x in steps of 1,000, dwell 360 ns, "
            "refocused at each magnification (the thesis: 20 images, 10k-30k, 360 ns).");
  SimRig rig(10000);
  std::vector<SweepPoint> pts;
  for (double m = 10000; m <= 30000; m += quick ? 10000 : 1000) {
    rig.set("magnification", m);
    rig.set("focus_step", std::round(rig.best_focus_step()));
    pts.push_back(measure(rig, m));
  }
  sweep_table(r, "magnification", pts);
  sweep_plot(r, "quality_fig_3_16_snr_vs_magnification.png",
             "SNR vs magnification (gold on carbon, 360 ns)", "magnification", false, pts);
}

// ------------------------------------------------------------------------------------------
// Figures 3.19 and 4.5: SNR and sharpness over a focus sweep.

void run_focus(Report& r, bool quick, double mag) {
  r.section("Figures 3.19 and 4.5: SNR and sharpness vs focus step",
            "Simulator gold on carbon at 5,000x (the depth of field spans several focus steps; "
            "at 10,000x it is under one step), dwell 360 ns, 512x512 8-bit, focus swept through "
            "the best focus step (truth). Figure 3.19: normalised variance and SNR; figure 4.5: "
            "the six functions the thesis compares, each scaled to [0, 1] over the sweep. At "
            "5,000x the in-focus probe (FWHM 42 nm) is one pixel wide, so the sharpest frames are "
            "undersampled: they hold real signal at the pixel scale, which every single-image "
            "estimator reads as noise.");
  SimRig rig(mag);
  const double best = rig.best_focus_step();
  const int half = quick ? 6 : 12;
  std::vector<double> steps;
  for (int d = -half; d <= half; d += (quick ? 2 : 1)) steps.push_back(std::round(best) + d);
  const std::vector<vision::SharpnessFunction> fig45 = {
      vision::SharpnessFunction::normalized_variance,
      vision::SharpnessFunction::modified_laplacian,
      vision::SharpnessFunction::brenner,
      vision::SharpnessFunction::vollath_autocorrelation,
      vision::SharpnessFunction::wavelet1,
      vision::SharpnessFunction::wavelet2};
  std::map<vision::SharpnessFunction, std::vector<double>> score;
  std::vector<SweepPoint> pts;
  for (double s : steps) {
    rig.set("focus_step", s);
    const SimFrame f = rig.grab();
    pts.push_back({s, image_snr_db(f.clean, f.noisy), f.truth.snr_db,
                   est(f.noisy, "highpass").snr_db, est(f.noisy, "median", 5).snr_db,
                   f.clipped_fraction});
    for (auto fn : vision::all_sharpness_functions())
      score[fn].push_back(vision::sharpness(f.noisy, fn));
  }
  r.md << "True best focus step: " << f2(best, 1) << ".\n\n";
  r.md << "| focus step | normalised variance | image SNR (dB) | highpass (dB) | median 5x5 (dB) "
          "|\n|---|---|---|---|---|\n";
  for (std::size_t i = 0; i < steps.size(); ++i) {
    r.md << "| " << f2(steps[i], 0) << " | "
         << f2(score[vision::SharpnessFunction::normalized_variance][i], 3) << " | "
         << f2(pts[i].truth_img) << " | " << f2(pts[i].highpass) << " | " << f2(pts[i].median5)
         << " |\n";
  }
  // Figure 3.19 (a) sharpness, (b) SNR.
  {
    PlotSeries nv{.label = "normalised variance",
                  .x = steps,
                  .y = score[vision::SharpnessFunction::normalized_variance],
                  .markers = true,
                  .colour = plot_palette()[0]};
    PlotOptions spec;
    spec.title = "Figure 3.19(a): sharpness vs focus step (gold on carbon, " + f2(mag, 0) + "x)";
    spec.x_label = "focus step";
    spec.y_label = "normalised variance";
    write_plot_png((r.out / "quality_fig_3_19a_sharpness_vs_focus.png").string(), {nv}, spec);
    PlotSeries a{.label = "image SNR (truth)", .markers = true, .colour = plot_palette()[0]};
    PlotSeries b{.label = "highpass estimate", .markers = true, .colour = plot_palette()[1]};
    PlotSeries c{.label = "median 5x5 (thesis)", .markers = true, .colour = plot_palette()[2]};
    for (const auto& p : pts) {
      a.x.push_back(p.x), a.y.push_back(p.truth_img);
      b.x.push_back(p.x), b.y.push_back(p.highpass);
      c.x.push_back(p.x), c.y.push_back(p.median5);
    }
    spec.title = "Figure 3.19(b): SNR vs focus step (gold on carbon, " + f2(mag, 0) + "x)";
    spec.y_label = "SNR (dB)";
    write_plot_png((r.out / "quality_fig_3_19b_snr_vs_focus.png").string(), {a, b, c}, spec);
    r.md << "\n![sharpness vs focus](quality_fig_3_19a_sharpness_vs_focus.png)\n"
         << "![SNR vs focus](quality_fig_3_19b_snr_vs_focus.png)\n";
  }
  // Figure 4.5 and the peak table.
  std::vector<PlotSeries> curves;
  r.md
      << "\n| function | peak at focus step | error (steps) | peak / trough |\n|---|---|---|---|\n";
  int c = 0;
  for (auto fn : vision::all_sharpness_functions()) {
    const auto& v = score[fn];
    const auto [lo, hi] = std::minmax_element(v.begin(), v.end());
    const double peak_step = steps[std::size_t(hi - v.begin())];
    r.md << "| " << vision::to_string(fn) << " | " << f2(peak_step, 0) << " | "
         << f2(peak_step - best, 1) << " | " << (*lo > 0 ? f2(*hi / *lo, 2) : std::string("-"))
         << " |\n";
    if (std::find(fig45.begin(), fig45.end(), fn) == fig45.end()) continue;
    PlotSeries s{.label = std::string(vision::to_string(fn)),
                 .x = steps,
                 .markers = true,
                 .colour = plot_palette()[std::size_t(c++) % plot_palette().size()]};
    for (double x : v) s.y.push_back(*hi > *lo ? (x - *lo) / (*hi - *lo) : 0.0);
    curves.push_back(s);
  }
  PlotOptions spec;
  spec.title = "Figure 4.5: sharpness functions over a focus sweep (scaled to [0, 1])";
  spec.x_label = "focus step";
  spec.y_label = "scaled score";
  spec.y_min = -0.05;
  spec.y_max = 1.15;
  write_plot_png((r.out / "quality_fig_4_5_sharpness_curves.png").string(), curves, spec);
  r.md << "\n![sharpness curves](quality_fig_4_5_sharpness_curves.png)\n";
}

// ------------------------------------------------------------------------------------------
// Figure 3.17: SNR after filament switch-on and the settling time found by the monitor.

void run_settling(Report& r, bool quick) {
  r.section("Figure 3.17: real-time SNR after filament switch-on, settling time",
            "Simulator tungsten gun switched on at t = 0 (WorldConfig::filament_on_s = 0), gold "
            "on carbon at 25,000x, 2 us dwell, one 512x512 frame every 30 s for 60 min (virtual "
            "clock). Every frame goes through vision::QualityMonitor (default estimator); the "
            "settling time is its robust fit (running median, tail level, Theil-Sen trend, "
            "0.5 dB band). The same fit on the simulator's own truth SNR per frame gives the "
            "reference settling time.");
  sim::WorldConfig c;
  c.specimen = "gold_on_carbon";
  c.seed = 11;
  c.drift = "none";
  c.filament_on_s = 0;
  auto w = std::make_shared<sim::World>(c);
  for (const auto& [k, v] : std::vector<std::pair<std::string, double>>{
           {"magnification", 25000}, {"dwell_ns", 2000}, {"brightness", 35}, {"contrast", 30}}) {
    if (auto st = w->set_param(k, v)) throw std::runtime_error(st.message());
  }
  if (auto st = w->set_param("focus_step", std::round(w->truth().best_focus_step))) {
    throw std::runtime_error(st.message());
  }
  vision::QualityMonitorConfig mc;
  mc.gate.min_snr_db = 12;
  mc.gate.require_settled = true;
  vision::QualityMonitor monitor(mc);
  monitor.mark_filament_on(double(w->now_ns()) * 1e-9);
  std::vector<vision::SnrSample> truth_series;
  const double period_s = quick ? 120 : 30, total_s = 3600;
  std::vector<std::string> gate_log;
  for (double t = 0; t <= total_s; t += period_s) {
    auto f = w->acquire();
    if (!f) throw std::runtime_error("acquisition failed: " + f.error().message());
    const auto& q = monitor.add_frame(**f);
    truth_series.push_back({q.t_s, w->truth().snr_db, q.sequence});
    if (std::fmod(t, 600) < period_s) {
      const auto d = monitor.gate();
      gate_log.push_back("| " + f2(t / 60, 0) + " | " + f2(q.snr.snr_db) + " | " +
                         (d.ok ? "yes" : "no") + " | " + d.reason + " |");
    }
    const double elapsed = double((*f)->header.scan_end_ns - (*f)->header.scan_start_ns) * 1e-9;
    w->advance_time_s(std::max(0.0, period_s - elapsed));
  }
  const auto fit = monitor.settling();
  const auto ref = vision::detect_settling(truth_series, mc.settling, monitor.series().front().t_s);
  r.md << "Monitor: " << fit.reason << " (settled: " << (fit.settled ? "yes" : "no")
       << ", residual spread " << f2(fit.residual_std_db) << " dB). Reference on the truth "
       << "SNR: " << ref.reason
       << ". Difference: " << f2(fit.settling_time_s - ref.settling_time_s, 0)
       << " s.\n\nGate answers during warm-up (floor " << f2(mc.gate.min_snr_db, 0)
       << " dB, settling required):\n\n| minute | SNR (dB) | ok | reason |\n|---|---|---|---|\n";
  for (const auto& l : gate_log) r.md << l << "\n";
  const auto series = monitor.series();
  const double t0 = series.front().t_s;
  PlotSeries raw{.label = "estimated SNR per frame",
                 .markers = true,
                 .line = false,
                 .colour = plot_palette()[1]};
  PlotSeries fitted{.label = "robust fit (monitor)", .colour = plot_palette()[0]};
  PlotSeries truth{.label = "simulator truth SNR", .colour = plot_palette()[2]};
  for (std::size_t i = 0; i < series.size(); ++i) {
    raw.x.push_back((series[i].t_s - t0) / 60), raw.y.push_back(series[i].snr_db);
    fitted.x.push_back(raw.x.back()), fitted.y.push_back(fit.fitted_db[i]);
    truth.x.push_back(raw.x.back()), truth.y.push_back(truth_series[i].snr_db);
  }
  // The y range leaves out the first minute (no beam yet: the floor value, -40 dB).
  double lo = 1e300, hi = -1e300;
  for (std::size_t i = 0; i < raw.x.size(); ++i) {
    if (raw.x[i] < 1.0) continue;
    lo = std::min({lo, raw.y[i], truth.y[i]});
    hi = std::max({hi, raw.y[i], truth.y[i]});
  }
  PlotSeries ts{.label = "settling time t_s = " + f2(fit.settling_time_s / 60, 1) + " min",
                .x = {fit.settling_time_s / 60, fit.settling_time_s / 60},
                .y = {lo - 1, hi + 1},
                .colour = plot_palette()[3]};
  PlotOptions spec;
  spec.y_min = lo - 1;
  spec.y_max = hi + 1;
  spec.legend = LegendCorner::lower_right;
  spec.title = "SNR after filament switch-on (simulated tungsten gun, 25,000x)";
  spec.x_label = "time since filament switch-on (min)";
  spec.y_label = "SNR (dB)";
  write_plot_png((r.out / "quality_fig_3_17_settling.png").string(), {raw, fitted, truth, ts},
                 spec);
  r.md << "\n![settling](quality_fig_3_17_settling.png)\n";
  std::printf("  settling: monitor %.0f s, reference %.0f s\n", fit.settling_time_s,
              ref.settling_time_s);
}

}  // namespace

int main(int argc, char** argv) {
  fs::path out = "docs/results";
  fs::path artimagen =
      fs::path(SEMSERVO_SOURCE_DIR_DEFAULT) / ".." / "shared" / "artimagen-dev" / "snr";
  std::set<std::string> only;
  bool quick = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "quality_experiments: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--out") {
      out = value();
    } else if (a == "--artimagen") {
      artimagen = value();
    } else if (a == "--only") {
      std::stringstream ss(value());
      for (std::string n; std::getline(ss, n, ',');) only.insert(n);
    } else if (a == "--quick") {
      quick = true;
    } else {
      std::fprintf(stderr,
                   "usage: quality_experiments [--out DIR] [--artimagen DIR] [--only NAME,...] "
                   "[--quick]\n");
      return 2;
    }
  }
  cv::setNumThreads(1);
  std::error_code ec;
  fs::create_directories(out, ec);
  if (ec) {
    std::fprintf(stderr, "quality_experiments: cannot create %s: %s\n", out.c_str(),
                 ec.message().c_str());
    return 1;
  }
  Report r;
  r.out = out;
  r.md << "# Image quality: experiment results\n\nGenerated by `" << kCommand
       << "` (add `--only NAME` for one experiment). Discussion: [quality.md](quality.md).\n";
  const std::vector<std::pair<std::string, std::function<void()>>> all = {
      {"artimagen", [&] { run_artimagen(r, artimagen); }},
      {"table_3_3", [&] { run_table_3_3(r, quick); }},
      {"median_bias", [&] { run_median_bias(r); }},
      {"table_3_1", [&] { run_table_3_1(r); }},
      {"table_3_2", [&] { run_table_3_2(r, quick); }},
      {"table_4_2", [&] { run_table_4_2(r, quick); }},
      {"fig_3_13", [&] { run_fig_3_13(r, quick); }},
      {"fig_3_16", [&] { run_fig_3_16(r, quick); }},
      {"focus", [&] { run_focus(r, quick, 5000); }},
      {"settling", [&] { run_settling(r, quick); }},
  };
  for (const auto& n : only) {
    if (std::none_of(all.begin(), all.end(), [&](const auto& e) { return e.first == n; })) {
      std::fprintf(stderr, "quality_experiments: unknown experiment '%s'\n", n.c_str());
      return 2;
    }
  }
  int failed = 0;
  for (const auto& [name, fn] : all) {
    if (!only.empty() && !only.count(name)) continue;
    std::printf("quality_experiments: %s\n", name.c_str());
    std::fflush(stdout);
    r.current = name;
    try {
      fn();
    } catch (const std::exception& e) {
      std::fprintf(stderr, "quality_experiments: %s failed: %s\n", name.c_str(), e.what());
      r.md << "\n**" << name << " failed:** " << e.what() << "\n";
      ++failed;
    }
  }
  const fs::path md = out / (only.empty() ? "quality_tables.md" : "quality_tables_partial.md");
  std::ofstream f(md);
  f << r.md.str();
  if (!f) {
    std::fprintf(stderr, "quality_experiments: cannot write %s\n", md.c_str());
    return 1;
  }
  std::printf("quality_experiments: wrote %s\n", md.c_str());
  return failed == 0 ? 0 : 1;
}
