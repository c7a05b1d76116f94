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

#include "../registration/synthetic_sem.hpp"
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

TEST_CASE("analyze snr --pair: the two-frame SNR of two frames, each frame's estimate beside it",
          "[unit][cli][snr]") {
  Fixture f;
  // Two frames of one field, B's content moved by (1.6, -2.3) px, white noise at 10 dB.
  const cv::Mat1f big = semservo::test::grain_scene(256 + 32, 256 + 32, 1.5, 21);
  const cv::Mat1f a0 = semservo::testing::crop_centre(big, 256);
  const cv::Mat1f b0 =
      semservo::testing::crop_centre(semservo::testing::fourier_shift(big, 1.6, -2.3), 256);
  const double s = semservo::test::std_of(a0);
  const double truth_db = 20 * std::log10(s / (s / std::pow(10.0, 0.5)));
  REQUIRE(
      cv::imwrite(f.p("fa.png"), semservo::test::add_noise(a0, s / std::pow(10.0, 0.5), 5, CV_8U)));
  REQUIRE(
      cv::imwrite(f.p("fb.png"), semservo::test::add_noise(b0, s / std::pow(10.0, 0.5), 6, CV_8U)));

  const Run r =
      run_cli("analyze snr --pair " + f.p("fa.png") + " " + f.p("fb.png") + " --json", f.dir);
  CHECK(r.exit_code == 0);
  REQUIRE(r.lines.size() == 1);
  const auto& j = r.lines[0];
  CHECK(j["method"] == "two_frame");
  CHECK(j["files"] == nlohmann::json::array({f.p("fa.png"), f.p("fb.png")}));
  CHECK(std::abs(j["snr_db"].get<double>() - truth_db) < 0.3);
  const double rho = j["rho"].get<double>();
  CHECK(j["snr_db"].get<double>() == Approx(10 * std::log10(rho / (1 - rho))));
  CHECK(j["noise_std"].get<double>() == Approx(s / std::pow(10.0, 0.5)).epsilon(0.05));
  CHECK(j["dx_px"].get<double>() == Approx(1.6).margin(0.05));
  CHECK(j["dy_px"].get<double>() == Approx(-2.3).margin(0.05));
  CHECK(j["overlap"].size() == 4);
  CHECK(j["overlap_fraction"].get<double>() > 0.8);
  CHECK(j["bit_depth"] == 8);
  REQUIRE(j["single"].size() == 2);
  for (int k = 0; k < 2; ++k) {
    CHECK(j["single"][k]["file"] == f.p(k ? "fb.png" : "fa.png"));
    CHECK(j["single"][k]["method"] == "highpass");
    CHECK(std::abs(j["single"][k]["snr_db"].get<double>() - truth_db) < 0.5);
    CHECK(j["single"][k]["minus_pair_db"].get<double>() ==
          Approx(j["single"][k]["snr_db"].get<double>() - j["snr_db"].get<double>()));
  }

  const Run text = run_cli("analyze snr --pair " + f.p("fa.png") + " " + f.p("fb.png"), f.dir);
  CHECK(text.exit_code == 0);

  const Run three = run_cli(
      "analyze snr --pair " + f.p("fa.png") + " " + f.p("fb.png") + " " + f.p("a.png") + " --json",
      f.dir);
  CHECK(three.exit_code != 0);
  CHECK_THAT(three.err, Catch::Contains("--pair takes exactly two files"));
  const Run sizes =
      run_cli("analyze snr --pair " + f.p("fa.png") + " " + f.p("b.tif") + " --json", f.dir);
  CHECK(sizes.exit_code != 0);
  CHECK(sizes.lines.empty());
  CHECK_THAT(sizes.err, Catch::Contains("A is 8-bit, B is 16-bit"));
  for (int k = 0; k < 2; ++k) {
    cv::Mat noise(256, 256, CV_8U);
    cv::randn(noise, 128, 30);
    REQUIRE(cv::imwrite(f.p(k ? "n1.png" : "n0.png"), noise));
  }
  const Run noise =
      run_cli("analyze snr --pair " + f.p("n0.png") + " " + f.p("n1.png") + " --json", f.dir);
  CHECK(noise.exit_code != 0);
  CHECK(noise.lines.empty());
  CHECK_THAT(noise.err, Catch::Contains("two-frame SNR refused: B does not register onto A"));
  const Run missing =
      run_cli("analyze snr --pair " + f.p("fa.png") + " " + f.p("missing.png"), f.dir);
  CHECK(missing.exit_code != 0);
  CHECK_THAT(missing.err, Catch::Contains("missing.png: no such file"));
}

// `analyze destripe`: a corrected copy beside the raw file, which stays untouched.
TEST_CASE("analyze destripe writes a corrected copy and leaves the raw file raw",
          "[unit][cli][destripe]") {
  Fixture f;
  const cv::Mat1f clean = semservo::test::grain_scene(256, 256, 1.2, 23);
  cv::RNG rng(31);
  cv::Mat1f striped = clean.clone();
  for (int y = 0; y < striped.rows; ++y) striped.row(y) += rng.gaussian(4.0);
  const cv::Mat raw = semservo::test::add_noise(striped, 2.0, 5, CV_8U);
  REQUIRE(cv::imwrite(f.p("striped.png"), raw));
  const auto rms_to_clean = [&](const cv::Mat& m) {
    cv::Mat1f d;
    m.convertTo(d, CV_32F);
    d -= clean;
    return std::sqrt(cv::mean(d.mul(d))[0]);
  };

  const Run r = run_cli("analyze destripe " + f.p("striped.png") + " -o " + f.p("out.png") +
                            " --rows-csv " + f.p("rows.csv") + " --json",
                        f.dir);
  CHECK(r.exit_code == 0);
  REQUIRE(r.lines.size() == 1);
  const auto& j = r.lines[0];
  CHECK(j["file"] == f.p("striped.png"));
  CHECK(j["bit_depth"] == 8);
  CHECK(j["rows_corrected"].get<int>() >= 200);
  CHECK(j["stripe_std"].get<double>() == Approx(4.0).margin(1.0));
  const cv::Mat out = cv::imread(f.p("out.png"), cv::IMREAD_UNCHANGED);
  REQUIRE(out.type() == CV_8UC1);
  REQUIRE(out.size() == raw.size());
  CHECK(rms_to_clean(out) < 0.75 * rms_to_clean(raw));
  // The raw file is what was written, pixel for pixel.
  const cv::Mat reread = cv::imread(f.p("striped.png"), cv::IMREAD_UNCHANGED);
  CHECK(cv::countNonZero(reread != raw) == 0);
  std::ifstream rows(f.p("rows.csv"));
  int lines = 0;
  for (std::string line; std::getline(rows, line);) ++lines;
  CHECK(lines == 257);

  const Run t =
      run_cli("analyze destripe " + f.p("b.tif") + " -o " + f.p("b_destriped.tif"), f.dir);
  CHECK(t.exit_code == 0);
  CHECK(cv::imread(f.p("b_destriped.tif"), cv::IMREAD_UNCHANGED).type() == CV_16UC1);

  const Run same =
      run_cli("analyze destripe " + f.p("striped.png") + " -o " + f.p("striped.png"), f.dir);
  CHECK(same.exit_code == 2);
  CHECK_THAT(same.err, Catch::Contains("the raw file stays raw"));
  CHECK(cv::countNonZero(cv::imread(f.p("striped.png"), cv::IMREAD_UNCHANGED) != raw) == 0);

  const Run bad =
      run_cli("analyze destripe " + f.p("bad.png") + " -o " + f.p("x.png") + " --json", f.dir);
  CHECK(bad.exit_code == 1);
  REQUIRE(bad.lines.size() == 1);
  CHECK_THAT(bad.lines[0]["error"].get<std::string>(), Catch::Contains("cannot read as an image"));
  CHECK_FALSE(fs::exists(f.dir / "x.png"));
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
