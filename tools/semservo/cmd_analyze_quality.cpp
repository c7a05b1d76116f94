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

namespace semservo::cli {
namespace {

struct QualityArgs {
  std::vector<std::string> files;
  std::string method;
  int median_kernel = 5;
  bool equalize = false;
  std::string roi;
  std::string function = "normalized_variance";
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

void run_snr(const QualityArgs& a, Context& ctx) {
  vision::SnrOptions o;
  o.method = a.method;
  o.median_kernel = a.median_kernel;
  o.equalize_histogram = a.equalize;
  try {
    o.roi = roi_option(a.roi);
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
  snr->callback([args, median, &ctx] {
    if (median->count() > 0 && args->method.empty()) args->method = "median";
    run_snr(*args, ctx);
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
