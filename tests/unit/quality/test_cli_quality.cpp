// `semservo analyze snr|sharpness|drift|focus-stack` on saved images, run as a user would.
#include <catch2/catch.hpp>

#include <sys/wait.h>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "synthetic.hpp"

namespace fs = std::filesystem;

namespace {

struct Run {
  int exit_code = -1;
  std::vector<nlohmann::json> lines;
  std::string err;
  std::string out;  ///< all of stdout
};

Run run_cli(const std::string& args, const fs::path& dir) {
  const fs::path err = dir / "stderr.txt";
  const std::string cmd = std::string(SEMSERVO_CLI_PATH) + " " + args + " 2>" + err.string();
  Run r;
  FILE* p = popen(cmd.c_str(), "r");
  REQUIRE(p != nullptr);
  std::string out;
  char buf[4096];
  while (std::fgets(buf, sizeof buf, p)) out += buf;
  const int status = pclose(p);
  r.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  r.out = out;
  std::istringstream in(out);
  for (std::string line; std::getline(in, line);) {
    if (!line.empty() && line[0] == '{') r.lines.push_back(nlohmann::json::parse(line));
  }
  std::ifstream e(err);
  r.err.assign(std::istreambuf_iterator<char>(e), {});
  return r;
}

struct Fixture {
  fs::path dir;
  double truth_db = 0;
  Fixture() {
    dir = fs::temp_directory_path() / ("semservo_cli_quality_" + std::to_string(::getpid()));
    fs::create_directories(dir);
    const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.2, 17);
    const double s = semservo::test::std_of(clean);
    const cv::Mat img8 = semservo::test::add_noise(clean, s / std::pow(10.0, 1.0), 3, CV_8U);
    const cv::Mat img16 = semservo::test::add_noise(clean, s / std::pow(10.0, 1.0), 3, CV_16U);
    cv::Mat1f n;
    img8.convertTo(n, CV_32F);
    truth_db = 20 * std::log10(s / semservo::test::std_of(n - clean));
    REQUIRE(cv::imwrite((dir / "a.png").string(), img8));
    REQUIRE(cv::imwrite((dir / "b.tif").string(), img16));
    std::ofstream(dir / "bad.png") << "not an image";
  }
  ~Fixture() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
  std::string p(const char* name) const { return (dir / name).string(); }
};

}  // namespace

TEST_CASE("analyze snr reports readable files as JSON lines and fails on the others",
          "[unit][cli][snr]") {
  Fixture f;
  const Run r = run_cli("analyze snr " + f.p("a.png") + " " + f.p("missing.png") + " " +
                            f.p("bad.png") + " " + f.p("b.tif") + " --json",
                        f.dir);
  CHECK(r.exit_code != 0);
  REQUIRE(r.lines.size() == 2);
  CHECK(r.lines[0]["file"] == f.p("a.png"));
  CHECK(r.lines[1]["file"] == f.p("b.tif"));
  for (const auto& j : r.lines) {
    CHECK(j["method"] == "highpass");
    CHECK(std::abs(j["snr_db"].get<double>() - f.truth_db) < 0.5);
    CHECK(j["noise_std"].get<double>() > 0);
    CHECK(j["signal_std"].get<double>() > 0);
  }
  CHECK(r.lines[1]["bit_depth"] == 16);
  CHECK_THAT(r.err, Catch::Contains("missing.png: no such file"));
  CHECK_THAT(r.err, Catch::Contains("bad.png: cannot read as an image"));

  const Run m = run_cli("analyze snr " + f.p("a.png") + " --median 7 --json", f.dir);
  CHECK(m.exit_code == 0);
  REQUIRE(m.lines.size() == 1);
  CHECK(m.lines[0]["method"] == "median");
  CHECK(m.lines[0]["median_kernel"] == 7);

  const Run bad = run_cli("analyze snr " + f.p("a.png") + " --method magic", f.dir);
  CHECK(bad.exit_code != 0);
  CHECK_THAT(bad.err, Catch::Contains("unknown method 'magic'"));
  const Run roi = run_cli("analyze snr " + f.p("a.png") + " --roi 250,250,40,40 --json", f.dir);
  CHECK(roi.exit_code != 0);
  CHECK_THAT(roi.err, Catch::Contains("outside"));
}

TEST_CASE("analyze sharpness scores every function, whole image or ROI", "[unit][cli][sharpness]") {
  Fixture f;
  const Run all = run_cli(
      "analyze sharpness " + f.p("a.png") + " " + f.p("b.tif") + " --function all --json", f.dir);
  CHECK(all.exit_code == 0);
  REQUIRE(all.lines.size() == 2 * 13);
  for (const auto& j : all.lines) {
    CHECK(j.contains("function"));
    CHECK(std::isfinite(j["score"].get<double>()));
  }
  const Run one = run_cli("analyze sharpness " + f.p("a.png") + " --roi 10,20,64,32 --json", f.dir);
  CHECK(one.exit_code == 0);
  REQUIRE(one.lines.size() == 1);
  CHECK(one.lines[0]["function"] == "normalized_variance");
  CHECK(one.lines[0]["roi"] == nlohmann::json::array({10, 20, 64, 32}));
  const Run unknown = run_cli("analyze sharpness " + f.p("a.png") + " --function sharpest", f.dir);
  CHECK(unknown.exit_code != 0);
  CHECK_THAT(unknown.err, Catch::Contains("unknown sharpness function 'sharpest'"));
}

TEST_CASE("analyze snr has no acf_foi: it reported the no-noise cap on noisy images",
          "[unit][cli][snr]") {
  Fixture f;
  const Run r = run_cli("analyze snr " + f.p("a.png") + " --method acf_foi --json", f.dir);
  CHECK(r.exit_code != 0);
  CHECK(r.lines.empty());
  CHECK_THAT(r.err, Catch::Contains("unknown method 'acf_foi'"));
}

TEST_CASE(
    "analyze drift: a run in which every frame is refused fails, and unreadable files are named",
    "[unit][cli][drift]") {
  Fixture f;
  for (int k = 0; k < 2; ++k) {
    cv::Mat noise(256, 256, CV_8U);
    cv::randn(noise, 128, 30);
    REQUIRE(cv::imwrite(f.p(k ? "noise1.png" : "noise0.png"), noise));
  }
  const Run all = run_cli("analyze drift " + f.p("a.png") + " " + f.p("noise0.png") + " " +
                              f.p("noise1.png") + " --json",
                          f.dir);
  CHECK(all.exit_code != 0);
  REQUIRE(all.lines.size() == 2);
  for (const auto& j : all.lines) CHECK(j["refused"] == true);
  CHECK_THAT(all.err, Catch::Contains("every frame was refused (2 of 2)"));

  // One registered frame is an answer: the refused one is marked, the run succeeds.
  const Run some = run_cli(
      "analyze drift " + f.p("a.png") + " " + f.p("a.png") + " " + f.p("noise0.png") + " --json",
      f.dir);
  CHECK(some.exit_code == 0);
  REQUIRE(some.lines.size() == 2);
  CHECK(some.lines[0]["refused"] == false);
  CHECK(some.lines[1]["refused"] == true);

  const Run missing = run_cli(
      "analyze drift " + f.p("a.png") + " " + f.p("missing.png") + " " + f.p("bad.png"), f.dir);
  CHECK(missing.exit_code != 0);
  CHECK_THAT(missing.err, Catch::Contains("missing.png: no such file"));
  CHECK_THAT(missing.err, Catch::Contains("bad.png: cannot read as an image"));
  const Run noref = run_cli("analyze drift " + f.p("missing.png") + " " + f.p("a.png"), f.dir);
  CHECK(noref.exit_code != 0);
  CHECK_THAT(noref.err, Catch::Contains("missing.png: no such file"));
}

TEST_CASE("analyze focus-stack refuses mixed bit depths and names missing and unreadable files",
          "[unit][cli][focus]") {
  Fixture f;
  const cv::Mat a = cv::imread(f.p("a.png"), cv::IMREAD_UNCHANGED);
  cv::Mat blurred, blurred16;
  cv::GaussianBlur(a, blurred, cv::Size(0, 0), 2.0);
  REQUIRE(cv::imwrite(f.p("blurred.png"), blurred));
  // A blurred image at 16 bits scores 257x its 8-bit copy and beat the sharp 8-bit one.
  blurred.convertTo(blurred16, CV_16U, 257.0);
  REQUIRE(cv::imwrite(f.p("blurred16.png"), blurred16));
  const Run ok = run_cli("analyze focus-stack " + f.p("blurred.png") + " " + f.p("a.png") + " " +
                             f.p("blurred.png") + " --json",
                         f.dir);
  CHECK(ok.exit_code == 0);
  REQUIRE(ok.lines.size() == 1);
  CHECK(ok.lines[0]["best_index"] == 1);

  const Run mixed = run_cli("analyze focus-stack " + f.p("a.png") + " " + f.p("blurred16.png") +
                                " " + f.p("blurred.png") + " --json",
                            f.dir);
  CHECK(mixed.exit_code != 0);
  CHECK(mixed.lines.empty());
  CHECK_THAT(mixed.err, Catch::Contains("mixed bit depths") &&
                            Catch::Contains("blurred16.png (16-bit)") &&
                            Catch::Contains("a.png is 8-bit"));

  const Run missing =
      run_cli("analyze focus-stack " + f.p("a.png") + " " + f.p("missing.png"), f.dir);
  CHECK(missing.exit_code != 0);
  CHECK_THAT(missing.err, Catch::Contains("missing.png: no such file"));
  const Run bad = run_cli("analyze focus-stack " + f.p("a.png") + " " + f.p("bad.png"), f.dir);
  CHECK(bad.exit_code != 0);
  CHECK_THAT(bad.err, Catch::Contains("bad.png: cannot read as an image"));
}

TEST_CASE("analyze snr prints the noise structure beside the SNR", "[unit][cli][snr][jitter]") {
  Fixture f;
  const Run r = run_cli("analyze snr " + f.p("a.png") + " " + f.p("b.tif") + " --json", f.dir);
  CHECK(r.exit_code == 0);
  REQUIRE(r.lines.size() == 2);
  for (const auto& j : r.lines) {
    INFO(j.dump());
    for (const char* k : {"snr_db", "noise_std", "signal_std", "white_noise_std",
                          "line_noise_fraction", "scan_correlation", "jitter_px"}) {
      REQUIRE(j.contains(k));
      CHECK(j[k].is_number());
    }
    // Ranges every estimate must respect: a std and a jitter are >= 0, the white part is no
    // more than the whole noise, a fraction is 0..1, a correlation -1..1.
    CHECK(j["white_noise_std"].get<double>() >= 0);
    CHECK(j["white_noise_std"].get<double>() <= j["noise_std"].get<double>() * (1 + 1e-9));
    CHECK(j["line_noise_fraction"].get<double>() >= 0);
    CHECK(j["line_noise_fraction"].get<double>() <= 1);
    CHECK(std::abs(j["scan_correlation"].get<double>()) <= 1);
    CHECK(j["jitter_px"].get<double>() >= 0);
  }
  // The text line: the structure compactly where the estimator measured it, nothing otherwise.
  const Run t = run_cli("analyze snr " + f.p("a.png"), f.dir);
  CHECK(t.exit_code == 0);
  INFO(t.out);
  CHECK_THAT(t.out, Catch::StartsWith(f.p("a.png") + ": SNR "));
  const Run j = run_cli("analyze snr " + f.p("a.png") + " --json", f.dir);
  REQUIRE(j.lines.size() == 1);
  // The default estimator measures it on this noisy image (white noise of known sd: its white
  // part is the whole noise).
  CHECK(j.lines[0]["white_noise_std"].get<double>() > 0);
  CHECK(j.lines[0]["white_noise_std"].get<double>() ==
        Approx(j.lines[0]["noise_std"].get<double>()).epsilon(0.1));
  CHECK_THAT(t.out, Catch::Contains(" white ") && Catch::Contains(", line ") &&
                        Catch::Contains(", r1 ") && Catch::Contains(" px"));
  const Run med = run_cli("analyze snr " + f.p("a.png") + " --median 5", f.dir);
  CHECK_THAT(med.out, !Catch::Contains(" jitter "));
}
