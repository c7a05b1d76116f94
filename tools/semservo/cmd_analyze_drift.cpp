// `semservo analyze drift REF FILE...`: drift of saved images relative to a reference.
#include <cmath>
#include <cstdio>
#include <exception>
#include <filesystem>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "cli.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/warp.hpp"

namespace semservo::cli {
namespace {

struct DriftArgs {
  std::string reference;
  std::vector<std::string> files;
  std::string method = "phase";  // the most accurate for translation
  std::string roi;
  std::string out_dir;
  std::string model = "homography";
  bool json = false;
};

int run_drift(const DriftArgs& a, bool json) {
  vision::RegistrationOptions opt;
  opt.method = vision::parse_registration_method(a.method);
  opt.roi = roi_option(a.roi);
  opt.keypoints.model = a.model;
  const auto ref_read = io::read_image(a.reference);
  if (!ref_read) {
    std::fprintf(stderr, "semservo analyze drift: reference %s\n",
                 ref_read.error().message().c_str());
    return 1;
  }
  const cv::Mat& ref = *ref_read;
  vision::Registrar reg(opt);
  reg.set_reference(ref);  // throws with a message naming a bad ROI
  if (!a.out_dir.empty()) std::filesystem::create_directories(a.out_dir);
  int failures = 0, refused = 0, registered = 0;
  for (const auto& file : a.files) {
    const auto read = io::read_image(file);
    std::string why;
    if (!read) {
      why = read.error().message();
    } else if (read->size() != ref.size()) {
      why = file + ": size " + std::to_string(read->cols) + "x" + std::to_string(read->rows) +
            " differs from the reference's " + std::to_string(ref.cols) + "x" +
            std::to_string(ref.rows);
    }
    if (!why.empty()) {
      std::fprintf(stderr, "semservo analyze drift: %s\n", why.c_str());
      if (json) std::printf("%s\n", nlohmann::json{{"file", file}, {"error", why}}.dump().c_str());
      ++failures;
      continue;
    }
    const cv::Mat& cur = *read;
    const vision::Registration r = reg.register_frame(cur);
    ++(r.ok ? registered : refused);
    if (json) {
      nlohmann::json o;
      o["file"] = file;
      o["method"] = r.method;
      o["dx"] = r.dx_px;
      o["dy"] = r.dy_px;
      o["rotation_deg"] = r.rotation_deg;
      o["scale"] = r.scale;
      std::vector<double> h;
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) h.push_back(r.H(i, j));
      o["H"] = h;
      o["confidence"] = r.confidence;
      o["ms"] = r.elapsed_ms;
      o["refused"] = !r.ok;
      if (!r.ok) o["reason"] = r.reason;
      if (!r.note.empty()) o["note"] = r.note;
      if (r.matches) {
        o["matches"] = r.matches;
        o["inliers"] = r.inliers;
      }
      std::printf("%s\n", o.dump().c_str());
    } else if (r.ok) {
      std::printf(
          "%s: dx %+.3f px  dy %+.3f px  rotation %+.4f deg  scale %.5f  confidence %.1f  (%s, "
          "%.1f ms)%s%s\n",
          file.c_str(), r.dx_px, r.dy_px, r.rotation_deg, r.scale, r.confidence, r.method.c_str(),
          r.elapsed_ms, r.note.empty() ? "" : "; ", r.note.c_str());
    } else {
      std::printf("%s: refused (%s): %s\n", file.c_str(), r.method.c_str(), r.reason.c_str());
    }
    if (!a.out_dir.empty() && r.ok) {
      const vision::CorrectedImage c = vision::correct_drift(cur, r.H);
      const auto out = std::filesystem::path(a.out_dir) /
                       (std::filesystem::path(file).stem().string() + "_corrected.png");
      cv::Mat img = c.image;
      if (img.depth() == CV_32F) img.convertTo(img, CV_16U);
      if (!cv::imwrite(out.string(), img)) {
        std::fprintf(stderr, "semservo analyze drift: cannot write '%s'\n", out.string().c_str());
        ++failures;
      }
    }
    std::fflush(stdout);
  }
  // Refused frames are reported per frame; when none could be registered the run has no answer.
  if (registered == 0 && refused > 0) {
    std::fprintf(stderr,
                 "semservo analyze drift: every frame was refused (%d of %d); no drift measured\n",
                 refused, static_cast<int>(a.files.size()));
    return 1;
  }
  return failures ? 1 : 0;
}

}  // namespace

void add_analyze_drift(CLI::App& analyze, Context& ctx) {
  auto args = std::make_shared<DriftArgs>();
  CLI::App* cmd =
      analyze.add_subcommand("drift", "drift of images relative to a reference (registration)");
  cmd->add_option("reference", args->reference, "reference image")->required();
  cmd->add_option("files", args->files, "images to register against the reference")->required();
  std::string methods;
  for (const auto& m : vision::registration_method_names())
    methods += (methods.empty() ? "" : "|") + m;
  cmd->add_option("--method", args->method,
                  methods +
                      " (default phase: most accurate translation; a pair it cannot trust, rotated "
                      "or scaled, goes to logpolar)")
      ->capture_default_str();
  cmd->add_option("--roi", args->roi, "region x,y,w,h in pixels, the same in every image");
  cmd->add_option("--model", args->model, "keypoint model: homography|affine|similarity")
      ->capture_default_str();
  cmd->add_option("--out-dir", args->out_dir, "write corrected images (inverse mapping) here");
  cmd->add_flag("--json", args->json, "one JSON object per file");
  cmd->callback([args, &ctx] {
    try {
      ctx.exit_code = run_drift(*args, args->json || ctx.json);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "semservo analyze drift: %s\n", e.what());
      ctx.exit_code = 1;
    }
  });
}

}  // namespace semservo::cli
