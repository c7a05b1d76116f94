// `semservo analyze snr` and `semservo analyze sharpness`: image quality of saved images.
#include <cstdio>
#include <exception>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "cli.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/vision/quality_monitor.hpp"
#include "semservo/vision/sharpness.hpp"
#include "semservo/vision/snr.hpp"
#include "semservo/vision/snr_pair.hpp"

namespace semservo::cli {
namespace {

struct QualityArgs {
  std::vector<std::string> files;
  std::string method;
  int median_kernel = 5;
  bool equalize = false;
  std::string roi;
  std::string function = "normalized_variance";
  bool pair = false;
};

/// Reads an 8- or 16-bit image as one grey channel; on failure returns empty and sets `why`
/// (which names the file).
cv::Mat read_grey(const std::string& file, std::string& why) {
  auto img = io::read_image(file);
  if (!img) {
    why = img.error().message();
    return {};
  }
  if (img->depth() != CV_8U && img->depth() != CV_16U) {
    why = file + ": unsupported pixel type (only 8- and 16-bit integer images)";
    return {};
  }
  return std::move(img).value();
}

void report_error(const std::string& why, Context& ctx) {
  std::fprintf(stderr, "semservo: %s\n", why.c_str());
  ctx.exit_code = 1;
}

/// The noise's structure, compactly, for the text line: "; white 2.910, line 31%, r1 0.12,
/// jitter 0.25 px"; empty for an estimator that does not measure it (white_noise_std 0).
std::string noise_structure_text(const vision::SnrEstimate& e) {
  if (!(e.white_noise_std > 0)) return {};
  char buf[160];
  std::snprintf(buf, sizeof buf, "; white %.3f, line %.0f%%, r1 %.2f, jitter %.2f px",
                e.white_noise_std, 100 * e.line_noise_fraction, e.scan_correlation, e.jitter_px);
  return buf;
}

/// The single-image estimator's options from the command line; false (usage error reported) on
/// a bad --roi.
bool snr_options(const QualityArgs& a, vision::SnrOptions& o, Context& ctx) {
  o.method = a.method;
  o.median_kernel = a.median_kernel;
  o.equalize_histogram = a.equalize;
  try {
    o.roi = roi_option(a.roi);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "semservo: %s\n", e.what());
    ctx.exit_code = 2;
    return false;
  }
  return true;
}

void run_snr(const QualityArgs& a, Context& ctx) {
  vision::SnrOptions o;
  if (!snr_options(a, o, ctx)) return;
  for (const auto& file : a.files) {
    std::string why;
    const cv::Mat img = read_grey(file, why);
    if (img.empty()) {
      report_error(why, ctx);
      continue;
    }
    vision::SnrEstimate e;
    try {
      e = vision::estimate_snr(img, o);
    } catch (const std::exception& ex) {
      report_error(file + ": " + ex.what(), ctx);
      continue;
    }
    if (ctx.json) {
      nlohmann::json j{{"file", file},
                       {"method", e.method},
                       {"width", img.cols},
                       {"height", img.rows},
                       {"bit_depth", img.depth() == CV_8U ? 8 : 16}};
      for (const auto& [name, value] : vision::snr_fields(e)) j[name] = value;
      if (e.method == "median") j["median_kernel"] = o.median_kernel;
      if (o.equalize_histogram) j["equalized"] = true;
      if (o.roi != cv::Rect()) j["roi"] = {o.roi.x, o.roi.y, o.roi.width, o.roi.height};
      std::printf("%s\n", j.dump().c_str());
    } else {
      std::printf("%s: SNR %.2f dB (noise std %.3f, signal std %.3f grey levels; %s)%s\n",
                  file.c_str(), e.snr_db, e.noise_std, e.signal_std, e.method.c_str(),
                  noise_structure_text(e).c_str());
    }
    std::fflush(stdout);
  }
}

/// `analyze snr --pair A B`: the two-frame SNR of two frames of the same field, next to each
/// frame's single-image estimate.
void run_snr_pair(const QualityArgs& a, Context& ctx) {
  if (a.files.size() != 2) {
    std::fprintf(stderr, "semservo: --pair takes exactly two files (frames A and B), got %zu\n",
                 a.files.size());
    ctx.exit_code = 2;
    return;
  }
  vision::SnrOptions o;
  if (!snr_options(a, o, ctx)) return;
  cv::Mat img[2];
  for (int k = 0; k < 2; ++k) {
    std::string why;
    img[k] = read_grey(a.files[k], why);
    if (img[k].empty()) {
      report_error(why, ctx);
      return;
    }
  }
  const std::string pair_name = a.files[0] + ", " + a.files[1];
  if (o.roi != cv::Rect() && (o.roi & cv::Rect(0, 0, img[0].cols, img[0].rows)) != o.roi) {
    report_error(pair_name + ": roi is outside the " + std::to_string(img[0].cols) + "x" +
                     std::to_string(img[0].rows) + " px frame",
                 ctx);
    return;
  }
  vision::SnrPairEstimate e;
  vision::SnrEstimate single[2];
  try {
    // Frames of different sizes go in whole, so the error names both sizes.
    e = o.roi == cv::Rect() || img[0].size() != img[1].size()
            ? vision::estimate_snr_pair(img[0], img[1])
            : vision::estimate_snr_pair(img[0](o.roi), img[1](o.roi));
    for (int k = 0; k < 2; ++k) single[k] = vision::estimate_snr(img[k], o);
  } catch (const std::exception& ex) {
    report_error(pair_name + ": " + ex.what(), ctx);
    return;
  }
  if (!e.ok) {
    report_error(pair_name + ": two-frame SNR refused: " + e.reason, ctx);
    return;
  }
  if (ctx.json) {
    nlohmann::json j{{"files", a.files},
                     {"method", "two_frame"},
                     {"snr_db", e.snr_db},
                     {"rho", e.rho},
                     {"noise_std", e.noise_std},
                     {"signal_std", e.signal_std},
                     {"dx_px", e.dx_px},
                     {"dy_px", e.dy_px},
                     {"confidence", e.confidence},
                     {"overlap", {e.overlap.x, e.overlap.y, e.overlap.width, e.overlap.height}},
                     {"overlap_fraction", e.overlap_fraction},
                     {"width", img[0].cols},
                     {"height", img[0].rows},
                     {"bit_depth", img[0].depth() == CV_8U ? 8 : 16}};
    for (int k = 0; k < 2; ++k) {
      j["single"].push_back({{"file", a.files[k]},
                             {"method", single[k].method},
                             {"snr_db", single[k].snr_db},
                             {"noise_std", single[k].noise_std},
                             {"signal_std", single[k].signal_std},
                             {"minus_pair_db", single[k].snr_db - e.snr_db}});
    }
    if (o.roi != cv::Rect()) j["roi"] = {o.roi.x, o.roi.y, o.roi.width, o.roi.height};
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf(
        "%s: two-frame SNR %.2f dB (rho %.4f, noise std %.3f, signal std %.3f grey levels; B "
        "moved by (%.3f, %.3f) px, %dx%d px compared, %.0f %% of the frame)\n",
        pair_name.c_str(), e.snr_db, e.rho, e.noise_std, e.signal_std, e.dx_px, e.dy_px,
        e.overlap.width, e.overlap.height, 100 * e.overlap_fraction);
    for (int k = 0; k < 2; ++k) {
      std::printf("  %s: single-image SNR %.2f dB (%s), %+.2f dB from the two-frame SNR\n",
                  a.files[k].c_str(), single[k].snr_db, single[k].method.c_str(),
                  single[k].snr_db - e.snr_db);
    }
  }
  std::fflush(stdout);
}

void run_sharpness(const QualityArgs& a, Context& ctx) {
  std::vector<vision::SharpnessFunction> functions;
  if (a.function == "all") {
    functions = vision::all_sharpness_functions();
  } else if (auto f = vision::parse_sharpness_function(a.function)) {
    functions.push_back(*f);
  } else {
    std::string known;
    for (auto g : vision::all_sharpness_functions()) {
      known += (known.empty() ? "" : ", ") + std::string(vision::to_string(g));
    }
    std::fprintf(stderr, "semservo: unknown sharpness function '%s' (known: %s, all)\n",
                 a.function.c_str(), known.c_str());
    ctx.exit_code = 2;
    return;
  }
  cv::Rect roi;
  try {
    roi = roi_option(a.roi);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "semservo: %s\n", e.what());
    ctx.exit_code = 2;
    return;
  }
  for (const auto& file : a.files) {
    std::string why;
    const cv::Mat img = read_grey(file, why);
    if (img.empty()) {
      report_error(why, ctx);
      continue;
    }
    for (auto f : functions) {
      double score = 0;
      try {
        score = vision::sharpness(img, f, roi);
      } catch (const std::exception& ex) {
        report_error(file + ": " + ex.what(), ctx);
        break;
      }
      if (ctx.json) {
        nlohmann::json j{
            {"file", file}, {"function", std::string(vision::to_string(f))}, {"score", score}};
        if (roi != cv::Rect()) j["roi"] = {roi.x, roi.y, roi.width, roi.height};
        std::printf("%s\n", j.dump().c_str());
      } else {
        std::printf("%s: %s %.6g\n", file.c_str(), std::string(vision::to_string(f)).c_str(),
                    score);
      }
    }
    std::fflush(stdout);
  }
}

}  // namespace

void add_analyze_quality(CLI::App& analyze, Context& ctx) {
  auto args = std::make_shared<QualityArgs>();

  std::string methods;
  for (const auto& m : vision::snr_method_names()) methods += (methods.empty() ? "" : ", ") + m;
  CLI::App* snr = analyze.add_subcommand("snr", "single-image SNR of saved images (PNG, TIFF)");
  snr->add_option("FILE", args->files, "8- or 16-bit images")->required();
  snr->add_option("--method", args->method,
                  "estimator: " + methods + " (default " + std::string(vision::kDefaultSnrMethod) +
                      "; median is the thesis' method)");
  CLI::Option* median = snr->add_option("--median", args->median_kernel,
                                        "median kernel size (3..17, odd); implies --method median")
                            ->capture_default_str();
  snr->add_flag("--equalize", args->equalize, "equalise the histogram first (thesis 3.2.1)");
  snr->add_option("--roi", args->roi, "region x,y,w,h in pixels (default whole image)");
  snr->add_flag("--json", ctx.json, "one JSON object per image");
  snr->add_flag("--pair", args->pair,
                "two-frame SNR (Frank and Al-Ali) of exactly two frames A B of the same field, "
                "after registration; each frame's single-image estimate beside it");
  snr->callback([args, median, &ctx] {
    if (median->count() > 0 && args->method.empty()) args->method = "median";
    if (args->pair) {
      run_snr_pair(*args, ctx);
    } else {
      run_snr(*args, ctx);
    }
  });

  CLI::App* sh = analyze.add_subcommand("sharpness", "sharpness scores of saved images");
  sh->add_option("FILE", args->files, "8- or 16-bit images")->required();
  sh->add_option("--function", args->function, "sharpness function name, or all")
      ->capture_default_str();
  sh->add_option("--roi", args->roi, "region x,y,w,h in pixels (default whole image)");
  sh->add_flag("--json", ctx.json, "one JSON object per image and function");
  sh->callback([args, &ctx] { run_sharpness(*args, ctx); });
}

}  // namespace semservo::cli
