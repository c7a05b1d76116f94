// Drift experiments on the simulated SEM (gold on carbon), reproducing thesis section 3.4.5:
//  - tables 3.4-3.5: homography by method at 10,000x and 20,000x after 900 s,
//  - table 3.6: MSE on the 90% ROI after correction (eq. 3.25), figure 3.25: disparity maps,
//  - table 3.7: time to estimate and correct one frame,
//  - tables 3.8-3.10 and figures 3.26-3.27: drift evolution at 10,000/15,000/20,000x, 30 frames
//    every 30 s,
// each with the simulator's true drift beside the estimate. Writes markdown and PNG.
// Usage: drift_experiments [--out DIR] [--seed N] [--frames N] [--quick (10 frames)]
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include <ctime>

#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "drift_rig.hpp"
#include "semservo/io/csv.hpp"
#include "semservo/io/plot.hpp"
#include "semservo/sim/world.hpp"
#include "semservo/vision/drift_model.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo/vision/warp.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

std::string f(double v, int d = 3) {
  char b[64];
  std::snprintf(b, sizeof b, "%.*f", d, v);
  return b;
}

using experiments::DriftRig;

// ---------- methods under test ----------
struct Method {
  std::string label;
  std::function<vision::Registration(const cv::Mat&, const cv::Mat&)> run;
};

vision::RegistrationOptions opts(vision::RegistrationMethod m,
                                 const std::string& model = "similarity") {
  vision::RegistrationOptions o;
  o.method = m;
  o.keypoints.model = model;
  return o;
}

/// The thesis' pipeline as it stood: the homography fitted on the corners' own positions (no
/// sub-pixel correspondence step), then the block refinement.
vision::RegistrationOptions corners_only(vision::RegistrationOptions o) {
  o.keypoints.subpixel = false;
  return o;
}

std::vector<Method> methods() {
  using vision::RegistrationMethod;
  auto reg = [](vision::RegistrationOptions o) {
    return [o](const cv::Mat& a, const cv::Mat& b) { return vision::register_images(a, b, o); };
  };
  std::vector<Method> m;
  m.push_back({"ORB, homography (thesis)", reg(opts(RegistrationMethod::Orb, "homography"))});
  m.push_back({"ORB, homography, corners only",
               reg(corners_only(opts(RegistrationMethod::Orb, "homography")))});
  m.push_back({"ORB, similarity", reg(opts(RegistrationMethod::Orb))});
  m.push_back({"FAST + rBRIEF", reg(opts(RegistrationMethod::FastBrief))});
  m.push_back({"AKAZE", reg(opts(RegistrationMethod::Akaze))});
  m.push_back({"SIFT", reg(opts(RegistrationMethod::Sift))});
  m.push_back({"Phase correlation (ours)", reg(opts(RegistrationMethod::Phase))});
  m.push_back({"Log-polar Fourier", reg(opts(RegistrationMethod::LogPolar))});
  m.push_back({"Consensus (phase + ORB)", reg(opts(RegistrationMethod::Consensus))});
  m.push_back({"cv::phaseCorrelate (Hann)", [](const cv::Mat& a, const cv::Mat& b) {
                 const auto t0 = std::chrono::steady_clock::now();
                 cv::Mat fa, fb, hann;
                 a.convertTo(fa, CV_64F);
                 b.convertTo(fb, CV_64F);
                 cv::createHanningWindow(hann, a.size(), CV_64F);
                 double resp = 0;
                 const cv::Point2d d = cv::phaseCorrelate(fa, fb, hann, &resp);
                 vision::Registration r;
                 r.ok = true;
                 r.method = "cv::phaseCorrelate";
                 r.H = cv::Matx33d(1, 0, d.x, 0, 1, d.y, 0, 0, 1);
                 r.dx_px = d.x;
                 r.dy_px = d.y;
                 r.confidence = resp;
                 r.elapsed_ms = std::chrono::duration<double, std::milli>(
                                    std::chrono::steady_clock::now() - t0)
                                    .count();
                 return r;
               }});
  return m;
}

double cpu_ms() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v[v.size() / 2];
}

cv::Mat to_u8(const cv::Mat& m) {
  cv::Mat o;
  if (m.depth() == CV_8U) return m.clone();
  cv::normalize(m, o, 0, 255, cv::NORM_MINMAX, CV_8U);
  return o;
}

// ---------- tables 3.4-3.7, figures 3.24-3.25 ----------
void evaluation(std::ostream& md, const fs::path& out, std::uint64_t seed) {
  md << "## Evaluation of the methods after 900 s (thesis tables 3.4-3.7, figures 3.24-3.25)\n\n"
     << "Reference frame at t = 0, current frame after 900 s, gold on carbon, 512x512, 360 ns "
        "dwell, "
        "`thesis` drift preset. Truth = the simulator's drift (px, averaged over each frame's "
        "scan), "
        "current minus reference. H maps reference px to current px; (H13, H23) is the translation "
        "at the image origin, (dx, dy) the displacement of the image centre. The simulator's "
        "`thesis` "
        "preset drifts at table 3.8's rate (about 1.5 px per 30 s at 10,000x), so 900 s bring "
        "about "
        "45 px at 10,000x; the thesis' own table 3.4 (-14, 10 px after 900 s) does not match that "
        "rate.\n\n"
        "How to read: fitted on the corners' own positions (*corners only*), the thesis' method "
        "(ORB, "
        "full 8-degree-of-freedom homography, eq. 3.23) lets keypoint noise into H11..H22 and H31, "
        "H32, "
        "so its translation is off by tenths of a pixel (as the thesis' tables 3.8-3.10 show: H11, "
        "H22 "
        "wander around 1 by up to 1%). The keypoint methods now re-locate every match to sub-pixel "
        "precision (Lucas-Kanade from the RANSAC model's prediction) and fit the model again on "
        "those "
        "correspondences, which brings the homography to a few hundredths of a pixel; a similarity "
        "model with block phase-correlation refinement, or phase correlation directly, does as "
        "well. MSE on "
        "the ROI (table 3.6) is dominated by the frames' noise once the drift is removed, so it "
        "ranks "
        "the methods only coarsely; the disparity RMS and the error against truth separate "
        "them.\n\n";
  const auto ms = methods();
  struct Row {
    std::string label;
    vision::Registration r;
    double mse = 0, time_ms = 0, wall_ms = 0, disparity_rms = 0;
  };
  std::map<double, std::vector<Row>> rows;
  std::map<double, cv::Point2d> truth;
  std::map<double, double> mse_uncorrected;
  for (double mag : {10000.0, 20000.0}) {
    DriftRig rig(mag, seed);
    auto [ref, t0] = rig.acquire();
    rig.world->advance_time_s(900.0 - 0.35);
    auto [cur, t1] = rig.acquire();
    truth[mag] = t1 - t0;
    const std::string tag = mag == 10000 ? "10k" : "20k";
    for (const auto& m : ms) {
      Row row;
      row.label = m.label;
      std::vector<double> times, walls;
      for (int rep = 0; rep < 3; ++rep) {
        const double c0 = cpu_ms();
        const auto a = std::chrono::steady_clock::now();
        row.r = m.run(ref, cur);
        if (row.r.ok) {
          const vision::CorrectedImage c =
              vision::correct_drift(cur, row.r.H);  // timed: estimate + correct
          (void)c;
        }
        times.push_back(cpu_ms() - c0);
        walls.push_back(
            std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - a)
                .count());
      }
      row.time_ms = median(times);
      row.wall_ms = median(walls);
      if (row.r.ok) {
        const vision::CorrectedImage c = vision::correct_drift(cur, row.r.H);
        const cv::Rect roi = vision::evaluation_roi(c, 0.9);
        row.mse = vision::mse_on_roi(ref, c.image, roi);
        const vision::DisparityMap d = vision::disparity_map(ref, c.image, roi, 64, 32);
        row.disparity_rms = d.rms_px;
        if (m.label == "ORB, homography (thesis)" || m.label == "Phase correlation (ours)") {
          const std::string which = m.label[0] == 'O' ? "orb" : "phase";
          cv::Mat vis;
          cv::cvtColor(to_u8(c.image), vis, cv::COLOR_GRAY2BGR);
          cv::rectangle(vis, roi, cv::Scalar(0, 0, 0), 2);
          cv::Mat refv;
          cv::cvtColor(to_u8(ref), refv, cv::COLOR_GRAY2BGR);
          cv::rectangle(refv, roi, cv::Scalar(0, 0, 0), 2);
          cv::Mat both;
          cv::hconcat(refv, vis, both);
          if (which == "orb")
            cv::imwrite((out / ("drift_fig3_24_" + tag + "_reference_corrected.png")).string(),
                        both);
          cv::imwrite((out / ("drift_fig3_25_" + tag + "_disparity_" + which + ".png")).string(),
                      vision::render_disparity(d, 0.5));
        }
      }
      rows[mag].push_back(row);
    }
    // Uncorrected, on the ROI a correction by the true drift would use.
    const cv::Matx33d Ht(1, 0, truth[mag].x, 0, 1, truth[mag].y, 0, 0, 1);
    mse_uncorrected[mag] =
        vision::mse_on_roi(ref, cur, vision::evaluation_roi(vision::correct_drift(cur, Ht), 0.9));
  }
  int table = 4;
  for (double mag : {10000.0, 20000.0}) {
    const cv::Point2d t = truth[mag];
    md << "### Table 3." << table++ << ": homography at " << static_cast<int>(mag)
       << "x after 900 s\n\n"
       << "True drift: dx = " << f(t.x) << " px, dy = " << f(t.y) << " px.\n\n"
       << "| Method | H11 | H12 | H21 | H22 | H13 | H23 | dx | dy | error (px) | rotation (deg) |\n"
       << "|---|---|---|---|---|---|---|---|---|---|---|\n";
    for (const auto& row : rows[mag]) {
      const auto& r = row.r;
      if (!r.ok) {
        md << "| " << row.label << " | refused: " << r.reason << " |||||||||| \n";
        continue;
      }
      md << "| " << row.label << " | " << f(r.H(0, 0), 4) << " | " << f(r.H(0, 1), 4) << " | "
         << f(r.H(1, 0), 4) << " | " << f(r.H(1, 1), 4) << " | " << f(r.H(0, 2)) << " | "
         << f(r.H(1, 2)) << " | " << f(r.dx_px) << " | " << f(r.dy_px) << " | "
         << f(std::hypot(r.dx_px - t.x, r.dy_px - t.y)) << " | " << f(r.rotation_deg, 4) << " |\n";
    }
    md << "| *simulator truth* | 1 | 0 | 0 | 1 | " << f(t.x) << " | " << f(t.y) << " | " << f(t.x)
       << " | " << f(t.y) << " | 0 | 0 |\n\n";
  }
  md << "### Table 3.6: MSE on the ROI (90% of the corrected region, eq. 3.25), grey levels "
        "squared\n\n"
     << "Disparity RMS = RMS of the block-wise (64 px blocks, 32 px step) phase-correlation "
        "displacement "
        "between reference and corrected ROI (figure 3.25). MSE includes the noise of both frames; "
        "the floor is what a perfect correction leaves.\n\n"
     << "| Method | MSE 10,000x | MSE 20,000x | disparity RMS 10,000x (px) | disparity RMS 20,000x "
        "(px) |\n"
     << "|---|---|---|---|---|\n";
  for (size_t i = 0; i < rows[10000.0].size(); ++i) {
    const Row& a = rows[10000.0][i];
    const Row& b = rows[20000.0][i];
    md << "| " << a.label << " | " << (a.r.ok ? f(a.mse, 2) : "refused") << " | "
       << (b.r.ok ? f(b.mse, 2) : "refused") << " | " << (a.r.ok ? f(a.disparity_rms, 3) : "-")
       << " | " << (b.r.ok ? f(b.disparity_rms, 3) : "-") << " |\n";
  }
  md << "| *uncorrected* | " << f(mse_uncorrected[10000.0], 2) << " | "
     << f(mse_uncorrected[20000.0], 2) << " | | |\n\n";
  md << "### Table 3.7: time to estimate and correct one 512x512 frame (ms, median of 3)\n\n"
     << "Process CPU time on one thread (cv::setNumThreads(1)); wall time in brackets, which on a "
        "shared, "
        "loaded machine is larger. Pairwise: both images processed per call, as in the thesis; the "
        "per-frame engine with a cached reference is faster (docs/performance.md). The first call "
        "for an "
        "image size also plans its FFTs (FFTW_MEASURE), which the median excludes.\n\n"
     << "| Method | 10,000x | 20,000x | thesis |\n|---|---|---|---|\n";
  const std::map<std::string, std::string> thesis = {{"ORB, homography (thesis)", "31"},
                                                     {"FAST + rBRIEF", "92 (FAST)"},
                                                     {"Phase correlation (ours)", "78"},
                                                     {"SIFT", "871 (SURF)"}};
  for (size_t i = 0; i < rows[10000.0].size(); ++i) {
    const auto it = thesis.find(rows[10000.0][i].label);
    md << "| " << rows[10000.0][i].label << " | " << f(rows[10000.0][i].time_ms, 1) << " ("
       << f(rows[10000.0][i].wall_ms, 0) << ") | " << f(rows[20000.0][i].time_ms, 1) << " ("
       << f(rows[20000.0][i].wall_ms, 0) << ") | " << (it == thesis.end() ? "" : it->second)
       << " |\n";
  }
  md << "\nFigures: `drift_fig3_24_10k_reference_corrected.png`, "
        "`drift_fig3_24_20k_reference_corrected.png` "
        "(reference | ORB-corrected frame, ROI drawn), "
        "`drift_fig3_25_{10k,20k}_disparity_{orb,phase}.png` "
        "(hue = direction, brightness = |d| up to 0.5 px).\n\n"
     << "![10k](drift_fig3_24_10k_reference_corrected.png)\n\n"
     << "![disparity 20k ORB](drift_fig3_25_20k_disparity_orb.png) "
     << "![disparity 20k phase](drift_fig3_25_20k_disparity_phase.png)\n\n";
}

// ---------- tables 3.8-3.10, figures 3.26-3.27 ----------
// thesis = true: the thesis' setting (360 ns dwell) with tables 3.8-3.10 and the figures; false:
// the accuracy conditions (dwell_ns chosen for 15-20 dB, brightness and contrast drawn
// anew for every frame within +-7.5% of the operating point, so up to 15% apart), summary only.
void evolution(std::ostream& md, const fs::path& out, std::uint64_t seed, int frames,
               double dwell_ns, bool thesis) {
  if (!thesis) {
    md << "## Drift evolution at 15-20 dB with brightness and contrast varying by up to 15%\n\n"
       << "The accuracy targets are stated at about 15-20 dB with brightness and contrast varying "
          "by up to "
          "15% between frames. At the thesis' 360 ns dwell the simulated frames are far noisier "
          "(SNR column "
          "above, estimated by semservo::vision::estimate_snr, which reads Artimagen's 10 and 14 "
          "dB frames "
          "as 10.0 and 14.1 dB), so the same sequences are run again at "
       << static_cast<int>(dwell_ns)
       << " ns dwell, with the simulator's brightness and contrast settings drawn anew for each "
          "frame "
          "within +-7.5% of 35 and 30. Same seeds, methods and truth as above.\n\n";
  } else {
    md << "## Drift evolution (thesis tables 3.8-3.10, figures 3.26-3.27)\n\n"
       << frames
       << " frames every 30 s at each magnification; reference = frame 0. ORB with the full "
          "homography (the thesis' method, with the sub-pixel correspondence step) and our phase "
          "correlation, beside the simulator's truth. *Corners only*: the same ORB homography "
          "fitted on the "
          "corners' own positions, as before the sub-pixel step.\n\n"
          "Where the corners-only error comes from (measured on these sequences): ORB corners are "
          "located "
          "to 0.55-0.68 px per axis against truth (FAST on a 1.2x pyramid at 3-6 dB); RANSAC at "
          "1.5 px keeps "
          "56-112 inliers per frame on average (of 70-160 matches); the 8-parameter homography on "
          "those inliers puts 0.24-0.41 px on the "
          "centre (a translation-only fit of the same inliers: 0.15-0.23 px, so the extra degrees "
          "of freedom "
          "cost about 1.7x); more features (1000) or MAGSAC bring it only to 0.12-0.15 px. "
          "Re-located by "
          "Lucas-Kanade (31 px window), the correspondences are good to 0.09-0.14 px per axis and "
          "RANSAC at "
          "0.5 px keeps 76-136 of them on average.\n\n";
  }
  const std::vector<double> mags = {10000, 15000, 20000};
  std::vector<io::PlotSeries> sx, sy, nx, ny;
  const cv::Scalar colours[] = {cv::Scalar(200, 60, 0), cv::Scalar(0, 140, 0),
                                cv::Scalar(0, 0, 200)};
  md << (thesis ? "### Summary\n\n" : "")
     << "| Magnification | pixel (nm) | SNR (dB) | ORB RMS error (px) | ORB corners only RMS error "
        "(px) | "
        "phase RMS error (px) | phase refused | fitted velocity phase (px/s) | fitted velocity "
        "truth (px/s) |\n"
        "|---|---|---|---|---|---|---|---|---|\n";
  std::mt19937 rng(static_cast<unsigned>(seed) * 7919u + 1u);
  std::uniform_real_distribution<double> gain(-0.075, 0.075);
  std::ostringstream tables;
  int table = 8;
  for (size_t mi = 0; mi < mags.size(); ++mi) {
    const double mag = mags[mi];
    DriftRig rig(mag, seed + static_cast<std::uint64_t>(mi));
    rig.set("dwell_ns", dwell_ns);
    const double pix_nm = rig.pixel_nm();
    vision::Registrar orb(opts(vision::RegistrationMethod::Orb, "homography"));
    vision::Registrar orb_corners(
        corners_only(opts(vision::RegistrationMethod::Orb, "homography")));
    vision::Registrar phase(opts(vision::RegistrationMethod::Phase));
    auto [ref, t0] = rig.acquire();
    double snr_sum = vision::estimate_snr(ref).snr_db;
    orb.set_reference(ref);
    orb_corners.set_reference(ref);
    phase.set_reference(ref);
    vision::LinearDriftModel model(static_cast<std::size_t>(frames)),
        truth_model(static_cast<std::size_t>(frames));
    io::PlotSeries ex{.label = "ORB " + std::to_string(static_cast<int>(mag)) + "x",
                      .colour = colours[mi]};
    io::PlotSeries tx{.label = "truth " + std::to_string(static_cast<int>(mag)) + "x",
                      .markers = true,
                      .line = false,
                      .colour = colours[mi]};
    io::PlotSeries ey = ex, ty = tx;
    io::PlotSeries enx = ex, eny = ex;
    double se_orb = 0, se_corners = 0, se_phase = 0;
    int refused = 0, n = 0;
    tables << "### Table 3." << table++ << ": homography at " << static_cast<int>(mag)
           << "x (pixel " << f(pix_nm, 2) << " nm)\n\n"
           << "| time x 30 s | H11 | H12 | H21 | H22 | H13 | H23 | phase dx | phase dy | true dx | "
              "true dy |\n"
           << "|---|---|---|---|---|---|---|---|---|---|---|\n";
    for (int k = 1; k < frames; ++k) {
      rig.world->advance_time_s(30.0 - 0.35);
      if (!thesis) {
        rig.set("brightness", 35 * (1 + gain(rng)));
        rig.set("contrast", 30 * (1 + gain(rng)));
      }
      auto [cur, tk] = rig.acquire();
      snr_sum += vision::estimate_snr(cur).snr_db;
      const cv::Point2d t = tk - t0;
      const vision::Registration o = orb.register_frame(cur);
      const vision::Registration c = orb_corners.register_frame(cur);
      const vision::Registration p = phase.register_frame(cur);
      const double time_s = 30.0 * k;
      if (o.ok)
        se_orb += std::pow(o.dx_px - t.x, 2) + std::pow(o.dy_px - t.y, 2);
      else
        se_orb += 100;
      se_corners += c.ok ? std::pow(c.dx_px - t.x, 2) + std::pow(c.dy_px - t.y, 2) : 100;
      if (p.ok) {
        se_phase += std::pow(p.dx_px - t.x, 2) + std::pow(p.dy_px - t.y, 2);
        model.add({time_s, p.dx_px, p.dy_px, 0, 1});
      } else {
        ++refused;
      }
      truth_model.add({time_s, t.x, t.y, 0, 1});
      ++n;
      ex.x.push_back(time_s);
      ex.y.push_back(o.dx_px);
      ey.x.push_back(time_s);
      ey.y.push_back(o.dy_px);
      tx.x.push_back(time_s);
      tx.y.push_back(t.x);
      ty.x.push_back(time_s);
      ty.y.push_back(t.y);
      enx.x.push_back(time_s);
      enx.y.push_back(o.dx_px * pix_nm);
      eny.x.push_back(time_s);
      eny.y.push_back(o.dy_px * pix_nm);
      if (k <= 10) {
        tables << "| " << k << " | "
               << (o.ok ? f(o.H(0, 0), 4) + " | " + f(o.H(0, 1), 4) + " | " + f(o.H(1, 0), 4) +
                              " | " + f(o.H(1, 1), 4) + " | " + f(o.H(0, 2), 4) + " | " +
                              f(o.H(1, 2), 4)
                        : "refused | | | | | ")
               << " | " << (p.ok ? f(p.dx_px, 4) : "refused") << " | "
               << (p.ok ? f(p.dy_px, 4) : "") << " | " << f(t.x, 4) << " | " << f(t.y, 4) << " |\n";
      }
    }
    tables << "\n";
    const auto pm = model.predict(0), pt = truth_model.predict(0);
    md << "| " << static_cast<int>(mag) << "x | " << f(pix_nm, 2) << " | "
       << f(snr_sum / (n + 1), 1) << " | " << f(std::sqrt(se_orb / n), 3) << " | "
       << f(std::sqrt(se_corners / n), 3) << " | "
       << f(std::sqrt(se_phase / std::max(1, n - refused)), 4) << " | " << refused << " | ("
       << f(pm.vx_px_per_s, 4) << ", " << f(pm.vy_px_per_s, 4) << ") | (" << f(pt.vx_px_per_s, 4)
       << ", " << f(pt.vy_px_per_s, 4) << ") |\n";
    sx.push_back(ex);
    sx.push_back(tx);
    sy.push_back(ey);
    sy.push_back(ty);
    nx.push_back(enx);
    ny.push_back(eny);
  }
  md << "\n";
  if (!thesis) return;
  md << tables.str();
  io::write_plot_png((out / "drift_fig3_26a_x.png").string(), sx,
                     {"Drift along x (ORB, lines; truth, circles)", "time (s)", "dx (px)"});
  io::write_plot_png((out / "drift_fig3_26b_y.png").string(), sy,
                     {"Drift along y (ORB, lines; truth, circles)", "time (s)", "dy (px)"});
  io::write_plot_png((out / "drift_fig3_27a_x_nm.png").string(), nx,
                     {"Drift along x in nm at each magnification (ORB)", "time (s)", "dx (nm)"});
  io::write_plot_png((out / "drift_fig3_27b_y_nm.png").string(), ny,
                     {"Drift along y in nm at each magnification (ORB)", "time (s)", "dy (nm)"});
  md << "Figures 3.26 (drift in px against time, per magnification) and 3.27 (the same in nm: the "
        "physical drift is common to all magnifications, the pixel drift scales with "
        "magnification):\n\n"
     << "![x](drift_fig3_26a_x.png)\n![y](drift_fig3_26b_y.png)\n"
     << "![x nm](drift_fig3_27a_x_nm.png)\n![y nm](drift_fig3_27b_y_nm.png)\n\n";
}

// ---------- third-party check: Artimagen sequences with known shifts and rotations ----------
void artimagen(std::ostream& md, const fs::path& dir) {
  if (!fs::exists(dir / "drift" / "truth.csv") || !fs::exists(dir / "rotation" / "truth.csv")) {
    std::fprintf(stderr, "drift_experiments: Artimagen set not found at %s; section skipped\n",
                 dir.string().c_str());
    return;
  }
  using vision::RegistrationMethod;
  struct M {
    std::string label;
    vision::RegistrationOptions o;
  };
  const std::vector<M> ms = {
      {"Phase correlation (ours)", opts(RegistrationMethod::Phase)},
      {"ORB, homography (thesis)", opts(RegistrationMethod::Orb, "homography")},
      {"ORB, homography, corners only", corners_only(opts(RegistrationMethod::Orb, "homography"))},
      {"ORB, similarity", opts(RegistrationMethod::Orb)},
      {"Log-polar Fourier", opts(RegistrationMethod::LogPolar)},
      {"Consensus", opts(RegistrationMethod::Consensus)}};
  md << "## Third-party check: Artimagen (../shared/artimagen-dev)\n\n"
     << "drift/: 10 frames of 512x512 at 15.4-18.0 dB, brightness and contrast between 0.85 and "
        "1.15 "
        "of nominal, reference frame_00; rotation/: "
     << io::read_csv(dir / "rotation" / "truth.csv").rows.size()
     << " pairs rotated by -4 to 4.5 deg and shifted by up to 10 px, 18 dB. Regenerate with the "
        "rest of "
        "this page (the section is skipped when the set is absent). "
        "Translation error against truth.csv (dx, dy; the rotation set's tx, ty at the centre). "
        "Phase "
        "correlation assumes a pure translation: on the rotation set its rotation guard (rotation "
        "and "
        "scale from the quadrants' shifts, above "
     << f(vision::RotationGuardOptions{}.max_rotation_deg, 2) << " deg or "
     << f(100 * vision::RotationGuardOptions{}.max_scale_change, 2)
     << " % scale) hands every pair to log-polar, and consensus "
        "compares log-polar with ORB there instead of phase correlation with ORB. Before the "
        "guard, "
        "phase correlation returned every rotated pair at peak significance 9-71 (refusal below "
        "8), "
        "0.2-2.4 px off, and consensus refused all five.\n\n"
     << "| Method | drift RMS (px) | rotation: max angle error (deg) | rotation: translation RMS "
        "(px) |\n"
     << "|---|---|---|---|\n";
  const auto drift = io::read_csv(dir / "drift" / "truth.csv").rows;
  const auto rot = io::read_csv(dir / "rotation" / "truth.csv").rows;
  for (const auto& m : ms) {
    vision::Registrar reg(m.o);
    reg.set_reference(cv::imread((dir / "drift" / "frame_00.png").string(), cv::IMREAD_UNCHANGED));
    double se = 0;
    int refused = 0;
    for (size_t k = 1; k < drift.size(); ++k) {
      char name[32];
      std::snprintf(name, sizeof name, "frame_%02zu.png", k);
      const vision::Registration r =
          reg.register_frame(cv::imread((dir / "drift" / name).string(), cv::IMREAD_UNCHANGED));
      if (!r.ok) {
        ++refused;
        continue;
      }
      se += std::pow(r.dx_px - std::stod(drift[k][1]), 2) +
            std::pow(r.dy_px - std::stod(drift[k][2]), 2);
    }
    const int n = static_cast<int>(drift.size()) - 1 - refused;
    md << "| " << m.label << " | " << (n > 0 ? f(std::sqrt(se / n), 4) : "-")
       << (refused ? " (" + std::to_string(refused) + " refused)" : "") << " | ";
    double max_angle = 0, se_t = 0;
    int nr = 0, rr = 0;
    for (const auto& row : rot) {
      const vision::Registration r = vision::register_images(
          cv::imread((dir / "rotation" / row[1]).string(), cv::IMREAD_UNCHANGED),
          cv::imread((dir / "rotation" / row[2]).string(), cv::IMREAD_UNCHANGED), m.o);
      if (!r.ok) {
        ++rr;
        continue;
      }
      max_angle = std::max(max_angle, std::abs(r.rotation_deg - std::stod(row[3])));
      se_t += std::pow(r.dx_px - std::stod(row[4]), 2) + std::pow(r.dy_px - std::stod(row[5]), 2);
      ++nr;
    }
    md << f(max_angle, 4) << (rr ? " (" + std::to_string(rr) + " refused)" : "") << " | "
       << (nr ? f(std::sqrt(se_t / nr), 4) : "-") << " |\n";
  }
  md << "\n";
}

}  // namespace

int main(int argc, char** argv) {
  fs::path out = fs::path(SEMSERVO_SOURCE_DIR_DEFAULT) / "docs" / "results";
  std::uint64_t seed = 3;
  int frames = 30;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--out" && i + 1 < argc)
      out = argv[++i];
    else if (a == "--seed" && i + 1 < argc)
      seed = std::stoull(argv[++i]);
    else if (a == "--frames" && i + 1 < argc)
      frames = std::max(3, std::stoi(argv[++i]));
    else if (a == "--quick")
      frames = 10;
    else {
      std::fprintf(stderr,
                   "usage: drift_experiments [--out DIR] [--seed N] [--frames N] [--quick]\n");
      return 2;
    }
  }
  cv::setNumThreads(
      1);  // single-thread timings, comparable with the thesis' and stable on shared cores
  try {
    fs::create_directories(out);
    std::ostringstream md;
    md << "# Drift registration on the simulated SEM\n\n"
       << "Regenerate: `BUILD/tools/experiments/drift_experiments --out docs/results --seed "
       << seed << " --frames " << frames
       << "` (or `scripts/experiments BUILD`). Simulator: semservo::sim::World, "
          "gold_on_carbon, drift preset `thesis`, seed "
       << seed
       << ". SURF (thesis) is patented and absent "
          "from Debian's OpenCV; SIFT and AKAZE stand beside ORB. FAST corners are described with "
          "ORB's "
          "rBRIEF because BRIEF (opencv_contrib xfeatures2d) is not packaged.\n\n";
    evaluation(md, out, seed);
    evolution(md, out, seed, frames, 360, true);
    evolution(md, out, seed, frames, 8000, false);
    artimagen(md, fs::path(SEMSERVO_SOURCE_DIR_DEFAULT) / ".." / "shared" / "artimagen-dev");
    std::ofstream(out / "drift.md") << md.str();
    std::printf("wrote %s\n", (out / "drift.md").string().c_str());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "drift_experiments: %s\n", e.what());
    return 1;
  }
  return 0;
}
