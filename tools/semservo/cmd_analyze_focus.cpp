// semservo analyze focus-stack / shape-from-focus: offline focus analysis of saved images.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "cli.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/io/ply.hpp"
#include "semservo/vision/focus_stack.hpp"
#include "semservo/vision/sharpness.hpp"

namespace semservo::cli {

namespace {

cv::Mat load_grey(const std::string& path) {
  auto im = io::read_image(path);
  if (!im) throw std::runtime_error(im.error().message());
  if (im->type() != CV_8UC1 && im->type() != CV_16UC1)
    throw std::runtime_error(path + ": only 8- or 16-bit grey images are supported");
  return std::move(im).value();
}

int bits(const cv::Mat& im) { return im.depth() == CV_8U ? 8 : 16; }

/// Loads a stack. Every image must have the first one's bit depth and size: a sharpness score
/// scales with the grey-level range, so a 16-bit copy in an 8-bit stack scores 257x higher and
/// would be picked as sharpest whatever its focus.
std::vector<cv::Mat> load_stack(const std::vector<std::string>& files) {
  std::vector<cv::Mat> stack;
  for (const auto& p : files) stack.push_back(load_grey(p));
  std::string deeper;
  for (std::size_t k = 1; k < stack.size(); ++k) {
    if (stack[k].depth() != stack[0].depth())
      deeper +=
          (deeper.empty() ? "" : ", ") + files[k] + " (" + std::to_string(bits(stack[k])) + "-bit)";
    else if (stack[k].size() != stack[0].size())
      throw std::runtime_error(files[k] + " is " + std::to_string(stack[k].cols) + "x" +
                               std::to_string(stack[k].rows) + ", " + files[0] + " is " +
                               std::to_string(stack[0].cols) + "x" + std::to_string(stack[0].rows) +
                               "; a stack needs one size");
  }
  if (!deeper.empty())
    throw std::runtime_error(
        "mixed bit depths: " + files[0] + " is " + std::to_string(bits(stack[0])) + "-bit, " +
        deeper + "; scores are not comparable across bit depths (convert the stack to one depth)");
  return stack;
}

std::vector<double> parse_list(const std::string& s, const char* what) {
  std::vector<double> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    try {
      std::size_t used = 0;
      out.push_back(std::stod(item, &used));
      if (used != item.size()) throw std::invalid_argument(item);
    } catch (const std::exception&) {
      throw std::runtime_error(std::string(what) + ": '" + item + "' is not a number");
    }
  }
  return out;
}

/// Colour-mapped height with a colour bar labelled in um and, when the pixel size is known, a
/// lateral scale bar.
cv::Mat render_height(const cv::Mat& height_um, double pixel_size_um) {
  double lo = 0, hi = 0;
  cv::minMaxLoc(height_um, &lo, &hi, nullptr, nullptr, height_um == height_um);  // NaN-safe
  const double span = hi > lo ? hi - lo : 1.0;
  cv::Mat norm;
  height_um.convertTo(norm, CV_8U, 255.0 / span, -lo * 255.0 / span);
  cv::Mat colour;
  cv::applyColorMap(norm, colour, cv::COLORMAP_VIRIDIS);
  const int bar_w = 110;
  cv::Mat canvas(colour.rows, colour.cols + bar_w, CV_8UC3, cv::Scalar(255, 255, 255));
  colour.copyTo(canvas(cv::Rect(0, 0, colour.cols, colour.rows)));
  const int top = 20, bottom = colour.rows - 20, x0 = colour.cols + 12;
  for (int y = top; y <= bottom; ++y) {
    const double t = 1.0 - static_cast<double>(y - top) / std::max(1, bottom - top);
    cv::Mat px(1, 1, CV_8U, cv::Scalar(t * 255));
    cv::Mat c;
    cv::applyColorMap(px, c, cv::COLORMAP_VIRIDIS);
    cv::line(canvas, {x0, y}, {x0 + 20, y}, cv::Scalar(c.at<cv::Vec3b>(0, 0)));
  }
  for (int k = 0; k <= 4; ++k) {
    const int y = top + (bottom - top) * k / 4;
    char label[32];
    std::snprintf(label, sizeof label, "%.1f", hi - span * k / 4.0);
    cv::putText(canvas, label, {x0 + 24, y + 4}, cv::FONT_HERSHEY_SIMPLEX, 0.4, {0, 0, 0}, 1);
  }
  cv::putText(canvas, "height um", {x0 - 4, 14}, cv::FONT_HERSHEY_SIMPLEX, 0.4, {0, 0, 0}, 1);
  if (pixel_size_um > 0) {
    // A round length near a fifth of the width.
    const double target = colour.cols * pixel_size_um / 5.0;
    const double p10 = std::pow(10.0, std::floor(std::log10(target)));
    const double len_um = target / p10 >= 5 ? 5 * p10 : target / p10 >= 2 ? 2 * p10 : p10;
    const int len_px = static_cast<int>(std::lround(len_um / pixel_size_um));
    const cv::Point a(15, colour.rows - 18), b(15 + len_px, colour.rows - 18);
    cv::line(canvas, a, b, {255, 255, 255}, 4);
    char label[32];
    std::snprintf(label, sizeof label, "%g um", len_um);
    cv::putText(canvas, label, {15, colour.rows - 26}, cv::FONT_HERSHEY_SIMPLEX, 0.5,
                {255, 255, 255}, 1);
  }
  return canvas;
}

}  // namespace

void add_analyze_focus(CLI::App& analyze, Context& ctx) {
  {
    struct Opts {
      std::vector<std::string> files;
      std::string function = "normalized_variance";
      std::string roi;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* cmd = analyze.add_subcommand(
        "focus-stack",
        "score a focus series with a sharpness function and pick the sharpest image");
    cmd->add_option("files", o->files, "images of the series, in focus order")->required();
    cmd->add_option("--function", o->function, "sharpness function")->capture_default_str();
    cmd->add_option("--roi", o->roi, "region x,y,w,h in pixels (default: whole image)");
    cmd->add_flag("--json", ctx.json, "print one JSON object");
    cmd->callback([o, &ctx] {
      const auto f = vision::parse_sharpness_function(o->function);
      if (!f) {
        std::string names;
        for (auto g : vision::all_sharpness_functions())
          names += " " + std::string(vision::to_string(g));
        throw std::runtime_error("--function '" + o->function + "' is unknown; one of:" + names);
      }
      const std::vector<cv::Mat> images = load_stack(o->files);
      const auto res = vision::score_focus_stack(images, *f, roi_option(o->roi));
      if (ctx.json) {
        nlohmann::json j;
        j["best_index"] = res.best_index;
        j["best_file"] = o->files[res.best_index];
        j["best_index_interpolated"] = res.best_index_interpolated;
        j["function"] = std::string(vision::to_string(*f));
        j["scores"] = res.scores;
        std::printf("%s\n", j.dump().c_str());
      } else {
        for (std::size_t k = 0; k < res.scores.size(); ++k)
          std::printf("%3zu  %-14.6g %s%s\n", k, res.scores[k], o->files[k].c_str(),
                      static_cast<int>(k) == res.best_index ? "  <- sharpest" : "");
        std::printf("best index %d (0-based), interpolated %.2f: %s\n", res.best_index,
                    res.best_index_interpolated, o->files[res.best_index].c_str());
      }
    });
  }
  {
    struct Opts {
      std::vector<std::string> files;
      std::string wd_um;
      std::string out_dir;
      int window = vision::ShapeFromFocusOptions{}.window;
      double smoothness = vision::ShapeFromFocusOptions{}.smoothness;
      double pixel_size_um = 0;
      double min_peak_ratio = vision::ShapeFromFocusOptions{}.min_peak_ratio;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* cmd = analyze.add_subcommand("shape-from-focus",
                                           "height map from a focus stack (thesis algorithm 2)");
    cmd->add_option("files", o->files, "images of the stack")->required();
    cmd->add_option("--wd-um", o->wd_um, "working distance of each image in um, comma separated")
        ->required();
    cmd->add_option("--out", o->out_dir, "output directory")->required();
    cmd->add_option("--window", o->window, "local normalised variance window n (odd)")
        ->capture_default_str();
    cmd->add_option("--smoothness", o->smoothness, "surface fit regularisation")
        ->capture_default_str();
    cmd->add_option("--pixel-size-um", o->pixel_size_um,
                    "pixel size, for x/y in um and a scale bar");
    cmd->add_option("--min-peak-ratio", o->min_peak_ratio,
                    "keep pixels whose focus peak exceeds the stack mean by this factor")
        ->capture_default_str();
    cmd->add_flag("--json", ctx.json, "print one JSON object");
    cmd->callback([o, &ctx] {
      const auto wd = parse_list(o->wd_um, "--wd-um");
      if (wd.size() != o->files.size())
        throw std::runtime_error("--wd-um has " + std::to_string(wd.size()) + " values for " +
                                 std::to_string(o->files.size()) + " images");
      const std::vector<cv::Mat> stack = load_stack(o->files);
      vision::ShapeFromFocusOptions opt;
      opt.window = o->window;
      opt.smoothness = o->smoothness;
      opt.min_peak_ratio = o->min_peak_ratio;
      const auto res = vision::shape_from_focus(stack, wd, opt);
      namespace fs = std::filesystem;
      fs::create_directories(o->out_dir);
      const std::string tiff = (fs::path(o->out_dir) / "height_um.tiff").string();
      const std::string ply = (fs::path(o->out_dir) / "surface.ply").string();
      const std::string png = (fs::path(o->out_dir) / "height.png").string();
      if (!cv::imwrite(tiff, res.height_um)) throw std::runtime_error(tiff + ": write failed");
      if (auto st = io::write_height_ply(ply, res.height_um, res.all_in_focus,
                                         {.pixel_size_um = o->pixel_size_um}))
        throw std::runtime_error(st.message());
      if (!cv::imwrite(png, render_height(res.height_um, o->pixel_size_um)))
        throw std::runtime_error(png + ": write failed");
      double lo = 0, hi = 0;
      cv::minMaxLoc(res.height_um, &lo, &hi);
      if (ctx.json) {
        nlohmann::json j;
        j["height_tiff"] = tiff;
        j["ply"] = ply;
        j["png"] = png;
        j["valid_fraction"] = res.valid_fraction;
        j["height_min_um"] = lo;
        j["height_max_um"] = hi;
        std::printf("%s\n", j.dump().c_str());
      } else {
        std::printf(
            "height %.2f .. %.2f um, %.1f %% of pixels carried depth\nwrote %s\n      %s\n      "
            "%s\n",
            lo, hi, 100 * res.valid_fraction, tiff.c_str(), ply.c_str(), png.c_str());
      }
    });
  }
}

}  // namespace semservo::cli
