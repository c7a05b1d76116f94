// The default SNR estimator on frames with line-correlated noise: the third-party snr-lines set
// (Artimagen specimens, shot noise and per-row gain/offset noise, some with scan-line jitter;
// truth.csv and rows/*.csv give the truth).
#include <catch2/catch.hpp>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>

#include "semservo/io/csv.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo_test/artimagen.hpp"

using namespace semservo::vision;
namespace fs = std::filesystem;

namespace {

fs::path snr_lines_dir() { return semservo::test::artimagen_dir("snr-lines"); }

struct LinesTruth {
  std::string file, kind;
  double snr_db = 0, line_noise_fraction = 0, jitter_rms_px = 0;
};

std::vector<LinesTruth> read_lines_truth(const fs::path& csv) {
  const auto t = semservo::io::read_csv(csv);
  const std::size_t file = t.column("file"), snr = t.column("snr_db"), kind = t.column("kind"),
                    lnf = t.column("line_noise_fraction"), jit = t.column("jitter_rms_px");
  std::vector<LinesTruth> rows;
  for (const auto& c : t.rows) {
    if (c.size() <= std::max({file, snr, kind, lnf, jit}) || c[file].empty()) continue;
    rows.push_back({c[file], c[kind], std::stod(c[snr]), std::stod(c[lnf]), std::stod(c[jit])});
  }
  return rows;
}

}  // namespace

TEST_CASE("default SNR estimator counts line noise on the snr-lines set", "[unit][snr][lines]") {
  const fs::path dir = snr_lines_dir();
  if (!fs::exists(dir / "truth.csv")) {
    WARN("snr-lines images not found at " << dir << ": skipped");
    return;
  }
  const auto rows = read_lines_truth(dir / "truth.csv");
  REQUIRE(rows.size() == 12);
  double abs_shot = 0, abs_line = 0, abs_line_white = 0;
  int n_shot = 0, n_line = 0;
  for (const auto& r : rows) {
    const cv::Mat img = cv::imread((dir / r.file).string(), cv::IMREAD_UNCHANGED);
    REQUIRE(!img.empty());
    const auto e = estimate_snr(img);
    SnrOptions white;
    white.method = "highpass_white";
    const double white_db = estimate_snr(img, white).snr_db;
    INFO(r.file << " (" << r.kind << ") truth " << r.snr_db << " dB, got " << e.snr_db
                << " dB (white-noise estimator " << white_db << "); line fraction "
                << r.line_noise_fraction << " got " << e.line_noise_fraction << "; jitter "
                << r.jitter_rms_px << " px got " << e.jitter_px << "; white std "
                << e.white_noise_std << ", scan correlation " << e.scan_correlation);
    const double err = std::abs(e.snr_db - r.snr_db);
    CHECK(std::abs(e.line_noise_fraction - r.line_noise_fraction) <= 0.05);
    CHECK(std::abs(e.jitter_px - r.jitter_rms_px) <= 0.05);
    CHECK(std::abs(e.scan_correlation) <= 0.05);  // the noise is white along the rows
    CHECK(e.white_noise_std <= e.noise_std + 1e-9);
    if (r.kind == "shot") {
      // 0.15 dB at 5-25 dB; at 26 dB the 8-bit rounding of the clean image correlates the
      // truth's noise along x (lag 1: 0.027) and both estimators read ~0.2 dB high.
      CHECK(err <= (r.snr_db <= 25 ? 0.15 : 0.25));
      CHECK(e.line_noise_fraction == 0.0);  // no false line noise on shot noise
      abs_shot += err;
      ++n_shot;
    } else {
      CHECK(err <= 0.5);
      abs_line += err;
      abs_line_white += std::abs(white_db - r.snr_db);
      ++n_line;
    }
  }
  REQUIRE(n_shot == 6);
  REQUIRE(n_line == 6);
  INFO("MAE shot " << abs_shot / n_shot << " dB, line " << abs_line / n_line
                   << " dB (white-noise estimator " << abs_line_white / n_line << " dB)");
  CHECK(abs_shot / n_shot <= 0.1);
  CHECK(abs_line / n_line <= 0.5);
  CHECK(abs_line_white / n_line > 1.5);  // the white-noise estimator misses the rows' noise
}
