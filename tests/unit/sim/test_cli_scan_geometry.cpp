// `semservo analyze scan-geometry` against the simulator's truth: a chessboard scanned through
// the simulated DAQ with the nominal half volts (4.85 V) on an instrument whose true half volts
// are 4.4 V and whose coils lag by a known tau, at zero settle; the command's half volts and tau
// match the truth, and a rescan with its half volts and settle has the World's geometry.
#include <catch2/catch.hpp>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <sstream>
#include <string>

#include "semservo/scan/scan_plan.hpp"
#include "sim_daq_plan_util.hpp"

using namespace semservo;
namespace fs = std::filesystem;

namespace {

struct Run {
  int code = -1;
  std::string out;
};

Run run_cli(const std::string& args) {
  const std::string cmd = std::string(SEMSERVO_CLI_PATH) + " " + args + " 2>&1";
  Run r;
  FILE* p = popen(cmd.c_str(), "r");
  REQUIRE(p);
  char buf[4096];
  while (std::fgets(buf, sizeof buf, p)) r.out += buf;
  const int st = pclose(p);
  r.code = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
  return r;
}

/// The last line of the output, as JSON (the command prints one object).
nlohmann::json last_json(const Run& r) {
  std::istringstream in(r.out);
  std::string line, last;
  while (std::getline(in, line))
    if (!line.empty() && line[0] == '{') last = line;
  REQUIRE(!last.empty());
  return nlohmann::json::parse(last);
}

std::string save16(const cv::Mat& img, const fs::path& path) {
  REQUIRE(cv::imwrite(path.string(), img));
  return path.string();
}

}  // namespace

TEST_CASE("analyze scan-geometry finds the true half volts, coil tau and a settle that works",
          "[sim][simdaq][scan][cli]") {
  const fs::path dir = fs::temp_directory_path() / "semservo_cli_scan_geometry";
  fs::create_directories(dir);
  sim::SimDaqConfig coils;
  coils.coil_tau_ns = 15'000;
  coils.half_x_v = coils.half_y_v = 4.4;
  simdaq::Raster r;
  r.w = r.h = 512;
  auto world = simdaq::rig(false);
  const double mag = *world->get_param("magnification");
  const auto truth = simdaq::edges_x(simdaq::world_frame(*simdaq::rig(false), r));

  scan::ScanSettings s;
  s.dwell_ns = 1000;
  s.bit_depth = 16;
  s.frame_settle_ns = 200'000;
  const cv::Mat fast = simdaq::play_plan(simdaq::rig(), s, scan::FieldVolts{}, coils);
  const std::string file = save16(fast, dir / "board.png");
  const fs::path toml = dir / "row.toml";
  const Run run = run_cli("analyze scan-geometry " + file +
                          " --pitch-um 5 --half-volts-x 4.85 --half-volts-y 4.85 --dwell-ns 1000 "
                          "--magnification " +
                          std::to_string(mag) + " --toml-out " + toml.string() + " --json");
  INFO(run.out);
  REQUIRE(run.code == 0);
  const auto j = last_json(run);
  const double hx = j["half_x_v"], hy = j["half_y_v"], tau_us = j["coil_tau_us"];
  const int settle = j["settle_samples"];
  WARN("scan-geometry: half volts " << hx << " / " << hy << " (true 4.4), tau " << tau_us
                                    << " us (true 15), settle " << settle << " samples, pixel "
                                    << j["pixel_size_nm_x"] << " nm");
  CHECK(std::abs(hx / 4.4 - 1) <= 0.005);
  CHECK(std::abs(hy / 4.4 - 1) <= 0.005);
  CHECK(std::abs(tau_us / 15.0 - 1) <= 0.05);

  auto cal = scan::FieldCalibration::from_toml_file(toml.string());
  REQUIRE(cal);
  const scan::FieldVolts v = cal->at(mag);
  CHECK(v.half_x_v == Approx(hx));
  s.settle_ns = settle * s.dwell_ns;
  s.settle_run_up = true;
  const cv::Mat again = simdaq::play_plan(simdaq::rig(), s, v, coils);
  const double err =
      simdaq::geometry_error_px(truth, simdaq::edges_x(again), coils.coil_tau_ns / s.dwell_ns);
  WARN("rescan with the calibrated half volts and settle: geometry error " << err << " px");
  CHECK(err <= 0.1);

  // Bad input: a frame with no chessboard, and impossible values, are refused by name.
  const Run flat =
      run_cli("analyze scan-geometry " + save16(cv::Mat(64, 64, CV_16U, 3000), dir / "flat.png") +
              " --pitch-um 5 --half-volts-x 4.85 --half-volts-y 4.85 --dwell-ns 1000");
  CHECK(flat.code == 1);
  CHECK(flat.out.find("chessboard") != std::string::npos);
  const Run neg = run_cli("analyze scan-geometry " + file +
                          " --pitch-um -5 --half-volts-x 4.85 --half-volts-y 4.85 --dwell-ns 1000");
  CHECK(neg.code == 1);
  CHECK(neg.out.find("--pitch-um") != std::string::npos);
  fs::remove_all(dir);
}
