#pragma once
// Helpers of the simulated-DAQ tests: a hand-made raster waveform (ramps along x, a run-up
// settle before each line), a scan of it through a StreamingDaq, and the reduction of the AI
// samples to pixels, written independently of the scan generator (common/src/scan).
#include <chrono>
#include <cmath>
#include <memory>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <string>
#include <vector>

#include "semservo/sim/sim_daq.hpp"
#include "semservo/sim/world.hpp"

namespace simdaq {

/// A raster of w x h pixels over the full field (pixel i's centre at field fraction
/// 2 (i + 0.5) / w - 1), each line preceded by `settle` AO samples that continue its ramp to the
/// left (a run-up: the beam is already moving at line speed when the first pixel comes).
struct Raster {
  int w = 256, h = 256;
  int settle = 0;           ///< run-up AO samples before each line (dropped)
  int frame_settle = 0;     ///< AO samples held on the first run-up point before the frame
  int k = 1;                ///< AI samples per AO sample (oversampling)
  double period_ns = 1000;  ///< AO period = pixel dwell
  double half_v = 4.85, centre_v = 0;  ///< the field volts the waveform assumes
  std::size_t line_samples() const { return static_cast<std::size_t>(settle + w); }
  std::size_t total_samples() const {
    return static_cast<std::size_t>(frame_settle) + line_samples() * static_cast<std::size_t>(h);
  }
  double x_v(double i) const { return centre_v + half_v * (2 * (i + 0.5) / w - 1); }
  double y_v(double j) const { return centre_v + half_v * (2 * (j + 0.5) / h - 1); }
};

inline std::vector<float> waveform(const Raster& r) {
  std::vector<float> xy;
  xy.reserve(2 * r.total_samples());
  for (int s = 0; s < r.frame_settle; ++s) {
    xy.push_back(static_cast<float>(r.x_v(-r.settle)));
    xy.push_back(static_cast<float>(r.y_v(0)));
  }
  for (int j = 0; j < r.h; ++j)
    for (int i = -r.settle; i < r.w; ++i) {
      xy.push_back(static_cast<float>(r.x_v(i)));
      xy.push_back(static_cast<float>(r.y_v(j)));
    }
  return xy;
}

/// The chessboard rig, quiet (no drift), with the stage at the far end of its travel
/// (100 um, 100 um): at seed 1 the field then lies inside one block of the rig (block (-1, -1),
/// 5 um squares, 23.5 px at 1000x over 512 px; test_scan_calibration.cpp checks the pitch on
/// the World's own frame) and the stage's creep has died away.
inline std::shared_ptr<semservo::sim::World> rig(bool noise = true) {
  semservo::sim::WorldConfig cfg;
  cfg.specimen = "chessboard";
  cfg.drift = "none";
  cfg.seed = 1;
  if (!noise) cfg.shot_noise = false, cfg.detector_noise = 0;
  auto w = std::make_shared<semservo::sim::World>(cfg);
  w->set_stage_voltage_v(0, 130);
  w->set_stage_voltage_v(1, 130);
  w->advance_time_s(1000);
  return w;
}

/// Plays the raster on `daq` (opened) and returns the AI values (volts), one stream.
inline std::vector<float> play(semservo::sim::SimDaq& daq, const Raster& r) {
  semservo::hw::DaqStreamConfig want;
  want.ao_period_ns = r.period_ns;
  want.ai_per_ao = r.k;
  want.ao_samples = r.total_samples();
  auto cfg = daq.prepare(want);
  if (!cfg) throw std::runtime_error(cfg.error().message());
  const std::vector<float> xy = waveform(r);
  const std::size_t block = 2 * r.line_samples() * 16;  // 16 lines a block
  std::size_t written = std::min(block, xy.size());
  if (auto st = daq.start(std::span<const float>(xy.data(), written)))
    throw std::runtime_error(st.message());
  std::vector<float> ai(r.total_samples() * static_cast<std::size_t>(r.k));
  std::size_t read = 0;
  const auto ms = std::chrono::milliseconds(20000);
  while (read < ai.size()) {
    if (written < xy.size()) {
      const std::size_t n = std::min(block, xy.size() - written);
      if (auto st = daq.write_ao(std::span<const float>(xy.data() + written, n), ms))
        throw std::runtime_error(st.message());
      written += n;
    }
    const std::size_t n = std::min(ai.size() - read, block / 2 * static_cast<std::size_t>(r.k));
    if (auto st = daq.read_ai(std::span<float>(ai.data() + read, n), ms))
      throw std::runtime_error(st.message());
    read += n;
  }
  daq.stop();
  return ai;
}

/// The AI values reduced to pixels: settle samples dropped, oversampled values averaged, volts
/// -> video level (black -10 V, white +10 V). CV_64F, h x w.
inline cv::Mat reduce(const Raster& r, const std::vector<float>& ai) {
  cv::Mat img(r.h, r.w, CV_64F);
  const std::size_t k = static_cast<std::size_t>(r.k);
  for (int j = 0; j < r.h; ++j)
    for (int i = 0; i < r.w; ++i) {
      const std::size_t ao = static_cast<std::size_t>(r.frame_settle) +
                             static_cast<std::size_t>(j) * r.line_samples() +
                             static_cast<std::size_t>(r.settle + i);
      double s = 0;
      for (std::size_t m = 0; m < k; ++m) s += ai[ao * k + m];
      img.at<double>(j, i) = (s / static_cast<double>(k) + 10.0) / 20.0;
    }
  return img;
}

/// The World's own frame at the raster's geometry (16 bit), as video level, CV_64F.
inline cv::Mat world_frame(semservo::sim::World& w, const Raster& r) {
  for (auto [name, v] : {std::pair{"width", double(r.w)},
                         {"height", double(r.h)},
                         {"dwell_ns", r.period_ns},
                         {"bit_depth", 16.0}})
    if (auto st = w.set_param(name, v)) throw std::runtime_error(st.message());
  auto f = w.acquire();
  if (!f) throw std::runtime_error(f.error().message());
  cv::Mat img;
  (*f)->image.convertTo(img, CV_64F, 1.0 / 65535.0);
  return img;
}

}  // namespace simdaq
