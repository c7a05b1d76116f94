// `semservo analyze destripe IN -o OUT`: a line-offset/gain corrected copy of a saved image, for
// display and analysis. The input is never overwritten: measurements belong on the raw file.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <exception>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "cli.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/vision/destripe.hpp"

namespace semservo::cli {
namespace {

struct DestripeArgs {
  std::string in, out, rows_csv;
  bool offsets_only = false;
  vision::DestripeOptions options;
};

double sd_of(const std::vector<double>& v) {
  double m = 0, s = 0;
  for (double x : v) m += x;
  m /= static_cast<double>(v.size());
  for (double x : v) s += (x - m) * (x - m);
  return std::sqrt(s / static_cast<double>(v.size()));
}

bool is_tiff(const std::string& path) {
  auto ext = std::filesystem::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return std::tolower(c); });
  return ext == ".tif" || ext == ".tiff";
}

/// Writes the corrected image: TIFF (keeping the input's pixel size and saying it is
/// destriped) or PNG, chosen by the extension.
core::Status write_corrected(const DestripeArgs& a, const vision::DestripeResult& d) {
  if (!is_tiff(a.out)) return io::write_png(a.out, d.image);
  double px_nm = 0;
  nlohmann::json meta = nlohmann::json::object();
  if (is_tiff(a.in)) {
    if (auto info = io::read_tiff_info(a.in)) {
      px_nm = info->pixel_size_nm;
      if (info->metadata.is_object()) meta = info->metadata;
    }
  }
  meta["destriped"] = {{"source", a.in},
                       {"stripe_std", d.stripe_std},
                       {"rows_corrected", d.rows_corrected},
                       {"fit_gain", a.options.fit_gain},
                       {"reference_rows", a.options.reference_rows}};
  return io::write_tiff(a.out, d.image, px_nm, meta);
}

core::Status write_rows(const std::string& path, const vision::DestripeResult& d) {
  std::ofstream f(path);
  f << "row,gain,offset\n";
  for (std::size_t y = 0; y < d.gain.size(); ++y)
    f << y << ',' << d.gain[y] << ',' << d.offset[y] << '\n';
  f.close();
  if (!f) return core::Error(core::Errc::unavailable, path + ": cannot write the row table");
  return {};
}

void print_result(const DestripeArgs& a, const cv::Mat& img, const vision::DestripeResult& d,
                  bool json) {
  if (json) {
    nlohmann::json j{{"file", a.in},
                     {"out", a.out},
                     {"width", img.cols},
                     {"height", img.rows},
                     {"bit_depth", img.depth() == CV_8U    ? 8
                                   : img.depth() == CV_16U ? 16
                                                           : 32},
                     {"stripe_std", d.stripe_std},
                     {"rows_corrected", d.rows_corrected},
                     {"max_abs_change", d.max_abs_change},
                     {"gain_sd", sd_of(d.gain)},
                     {"offset_sd", sd_of(d.offset)},
                     {"fit_gain", a.options.fit_gain}};
    if (!a.rows_csv.empty()) j["rows_csv"] = a.rows_csv;
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf(
        "%s -> %s: stripe std %.3f grey levels removed, %d of %d rows corrected (gain sd %.4f, "
        "offset sd %.3f, largest change %.2f)\n",
        a.in.c_str(), a.out.c_str(), d.stripe_std, d.rows_corrected, img.rows, sd_of(d.gain),
        sd_of(d.offset), d.max_abs_change);
  }
  std::fflush(stdout);
}

int run_destripe(DestripeArgs a, bool json) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(a.out, ec) && fs::equivalent(a.in, a.out, ec)) {
    std::fprintf(stderr, "semservo analyze destripe: -o %s is the input: the raw file stays raw\n",
                 a.out.c_str());
    return 2;
  }
  a.options.fit_gain = !a.offsets_only;
  auto img = io::read_image(a.in);
  std::string why;
  vision::DestripeResult d;
  if (!img) {
    why = img.error().message();
  } else {
    try {
      d = vision::destripe(*img, a.options);
    } catch (const std::exception& e) {
      why = a.in + ": " + e.what();
    }
  }
  core::Status st;  // falsy = written
  if (why.empty()) st = write_corrected(a, d);
  if (why.empty() && !st && !a.rows_csv.empty()) st = write_rows(a.rows_csv, d);
  if (why.empty() && st) why = st.message();
  if (!why.empty()) {
    std::fprintf(stderr, "semservo analyze destripe: %s\n", why.c_str());
    if (json) std::printf("%s\n", nlohmann::json{{"file", a.in}, {"error", why}}.dump().c_str());
    return 1;
  }
  print_result(a, *img, d, json);
  return 0;
}

}  // namespace

void add_analyze_destripe(CLI::App& analyze, Context& ctx) {
  auto args = std::make_shared<DestripeArgs>();
  CLI::App* c = analyze.add_subcommand(
      "destripe",
      "line offset/gain corrected copy of a saved image, for display and analysis (the input "
      "stays raw; measure on it)");
  c->add_option("IN", args->in, "8- or 16-bit (or float TIFF) image")->required();
  c->add_option("-o,--out", args->out, "corrected image (.png, or .tif keeping the pixel size)")
      ->required();
  c->add_option("--rows", args->options.reference_rows,
                "k: each row's reference is the median of rows y-k..y+k")
      ->capture_default_str();
  c->add_option("--iterations", args->options.iterations, "rounds of fit and correction")
      ->capture_default_str();
  c->add_flag("--offsets-only", args->offsets_only, "correct line offsets only (gains stay 1)");
  c->add_option("--rows-csv", args->rows_csv, "write each row's gain and offset to this CSV");
  c->add_flag("--json", ctx.json, "one JSON object");
  c->callback([args, &ctx] { ctx.exit_code = run_destripe(*args, ctx.json); });
}

}  // namespace semservo::cli
