#include "semservo/tasks/run_dir.hpp"

#include <algorithm>
#include <cmath>
#include <fstream>

#include <fmt/format.h>
#include <tiffio.h>

namespace semservo::tasks {

namespace fs = std::filesystem;
using core::Errc;
using core::Error;

nlohmann::json header_to_json(const core::FrameHeader& h) {
  return {{"sequence", h.sequence},
          {"scan_start_ns", h.scan_start_ns},
          {"scan_end_ns", h.scan_end_ns},
          {"width", h.width},
          {"height", h.height},
          {"bit_depth", h.bit_depth},
          {"pixel_size_nm", h.pixel_size_nm},
          {"dwell_ns", h.dwell_ns},
          {"magnification", h.magnification},
          {"wd_mm", h.wd_mm},
          {"focus_step", h.focus_step},
          {"scan_rotation_deg", h.scan_rotation_deg},
          {"stage_um", {h.stage.x_um, h.stage.y_um, h.stage.z_um}},
          {"settings_generation", h.settings_generation},
          {"line_repeat", h.line_repeat},
          {"frame_repeat", h.frame_repeat},
          {"beam_kv", h.beam_kv},
          {"probe_current_pa", h.probe_current_pa}};
}

core::Status write_tiff(const std::string& path, const core::Frame& frame,
                        const std::string& description) {
  const cv::Mat& m = frame.image;
  if (m.empty() || (m.type() != CV_8UC1 && m.type() != CV_16UC1)) {
    return Error(Errc::invalid_argument, fmt::format("cannot save {}: image must be 8- or 16-bit grey", path));
  }
  TIFFSetWarningHandler(nullptr);
  TIFF* t = TIFFOpen(path.c_str(), "w");
  if (t == nullptr) return Error(Errc::unavailable, fmt::format("cannot create {}", path));
  const int bits = m.type() == CV_8UC1 ? 8 : 16;
  TIFFSetField(t, TIFFTAG_IMAGEWIDTH, static_cast<uint32_t>(m.cols));
  TIFFSetField(t, TIFFTAG_IMAGELENGTH, static_cast<uint32_t>(m.rows));
  TIFFSetField(t, TIFFTAG_BITSPERSAMPLE, bits);
  TIFFSetField(t, TIFFTAG_SAMPLESPERPIXEL, 1);
  TIFFSetField(t, TIFFTAG_PHOTOMETRIC, PHOTOMETRIC_MINISBLACK);
  TIFFSetField(t, TIFFTAG_PLANARCONFIG, PLANARCONFIG_CONTIG);
  TIFFSetField(t, TIFFTAG_COMPRESSION, COMPRESSION_NONE);
  TIFFSetField(t, TIFFTAG_ROWSPERSTRIP, static_cast<uint32_t>(m.rows));
  TIFFSetField(t, TIFFTAG_SOFTWARE, "semservo");
  TIFFSetField(t, TIFFTAG_IMAGEDESCRIPTION, description.c_str());
  if (frame.header.pixel_size_nm > 0) {
    const float px_per_cm = static_cast<float>(1e7 / frame.header.pixel_size_nm);
    TIFFSetField(t, TIFFTAG_RESOLUTIONUNIT, RESUNIT_CENTIMETER);
    TIFFSetField(t, TIFFTAG_XRESOLUTION, px_per_cm);
    TIFFSetField(t, TIFFTAG_YRESOLUTION, px_per_cm);
  }
  bool ok = true;
  for (int r = 0; r < m.rows && ok; ++r) {
    ok = TIFFWriteScanline(t, const_cast<uchar*>(m.ptr(r)), static_cast<uint32_t>(r), 0) >= 0;
  }
  TIFFClose(t);
  if (!ok) return Error(Errc::unavailable, fmt::format("write error on {}", path));
  return {};
}

core::Result<std::string> read_tiff_description(const std::string& path) {
  TIFFSetWarningHandler(nullptr);
  TIFFSetErrorHandler(nullptr);
  TIFF* t = TIFFOpen(path.c_str(), "r");
  if (t == nullptr) return Error(Errc::not_found, fmt::format("cannot open TIFF {}", path));
  char* desc = nullptr;
  std::string out;
  if (TIFFGetField(t, TIFFTAG_IMAGEDESCRIPTION, &desc) == 1 && desc != nullptr) out = desc;
  TIFFClose(t);
  return out;
}

core::Result<RunDir> RunDir::create(const fs::path& root, const std::string& run_id) {
  std::error_code ec;
  fs::create_directories(root, ec);
  if (ec) return Error(Errc::unavailable, fmt::format("cannot create runs folder {}: {}", root.string(), ec.message()));
  RunDir d;
  d.path_ = root / run_id;
  if (!fs::create_directory(d.path_, ec) || ec) {
    return Error(Errc::unavailable, fmt::format("cannot create run folder {}: {}", d.path_.string(),
                                                ec ? ec.message() : "already exists"));
  }
  fs::create_directory(d.path_ / "frames", ec);
  fs::create_directory(d.path_ / "plots", ec);
  return d;
}

core::Status RunDir::write_json(const std::string& name, const nlohmann::json& j) const {
  const fs::path p = path_ / name, tmp = path_ / (name + ".tmp");
  {
    std::ofstream f(tmp);
    if (!f) return Error(Errc::unavailable, fmt::format("cannot write {}", p.string()));
    f << j.dump(2) << "\n";
    if (!f) return Error(Errc::unavailable, fmt::format("write error on {}", p.string()));
  }
  std::error_code ec;
  fs::rename(tmp, p, ec);  // readers never see a half-written file
  if (ec) return Error(Errc::unavailable, fmt::format("cannot write {}: {}", p.string(), ec.message()));
  return {};
}

core::Result<std::string> RunDir::save_frame(const std::string& name, const core::Frame& frame,
                                             const nlohmann::json& extra) {
  std::string safe;
  for (char c : name) safe.push_back(std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '_' || c == '.' ? c : '_');
  const std::string rel = "frames/" + safe + ".tiff";
  nlohmann::json desc = {{"semservo_frame", header_to_json(frame.header)}};
  if (!extra.is_null()) desc["extra"] = extra;
  if (auto st = write_tiff((path_ / rel).string(), frame, desc.dump())) return st;
  frames_.push_back(rel);
  return rel;
}

void IterationLog::add(std::uint32_t iteration, std::uint64_t frame_sequence, double t_s,
                       const std::map<std::string, double>& metrics) {
  for (const auto& [k, v] : metrics) {
    if (std::find(names_.begin(), names_.end(), k) == names_.end()) names_.push_back(k);
  }
  rows_.push_back({iteration, frame_sequence, t_s, metrics});
}

std::vector<double> IterationLog::column(const std::string& name) const {
  std::vector<double> out;
  out.reserve(rows_.size());
  for (const auto& r : rows_) {
    if (name == "iteration") out.push_back(r.iteration);
    else if (name == "frame") out.push_back(static_cast<double>(r.frame));
    else if (name == "t_s") out.push_back(r.t_s);
    else {
      auto it = r.m.find(name);
      out.push_back(it == r.m.end() ? NAN : it->second);
    }
  }
  return out;
}

core::Status IterationLog::write_csv(const std::string& path) const {
  std::ofstream f(path);
  if (!f) return Error(Errc::unavailable, fmt::format("cannot write {}", path));
  f << "iteration,frame,t_s";
  for (const auto& n : names_) f << "," << n;
  f << "\n";
  for (const auto& r : rows_) {
    f << r.iteration << "," << r.frame << "," << fmt::format("{:.6f}", r.t_s);
    for (const auto& n : names_) {
      auto it = r.m.find(n);
      f << ",";
      if (it != r.m.end() && std::isfinite(it->second)) f << fmt::format("{:.9g}", it->second);
    }
    f << "\n";
  }
  if (!f) return Error(Errc::unavailable, fmt::format("write error on {}", path));
  return {};
}

namespace {

nlohmann::json read_json(const fs::path& p) {
  std::ifstream f(p);
  if (!f) return nullptr;
  try {
    return nlohmann::json::parse(f);
  } catch (const nlohmann::json::exception&) {
    return nullptr;
  }
}

}  // namespace

std::vector<RunRecord> list_runs(const fs::path& root) {
  std::vector<RunRecord> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(root, ec)) {
    if (!e.is_directory() || !fs::exists(e.path() / "params.json")) continue;
    out.push_back({e.path().filename().string(), e.path(), read_json(e.path() / "summary.json"),
                   read_json(e.path() / "params.json")});
  }
  // Run ids start with a UTC timestamp, so name order is time order.
  std::sort(out.begin(), out.end(), [](const auto& a, const auto& b) { return a.run_id > b.run_id; });
  return out;
}

core::Result<RunRecord> find_run(const fs::path& root, const std::string& run_id) {
  if (run_id.empty() || run_id.find('/') != std::string::npos || run_id.find("..") != std::string::npos) {
    return Error(Errc::invalid_argument, fmt::format("'{}' is not a run id", run_id));
  }
  std::vector<RunRecord> matches;
  for (auto& r : list_runs(root)) {
    if (r.run_id == run_id) return r;
    if (r.run_id.find(run_id) != std::string::npos) matches.push_back(std::move(r));
  }
  if (matches.size() == 1) return matches.front();
  if (matches.empty()) return Error(Errc::not_found, fmt::format("no run '{}' under {}", run_id, root.string()));
  return Error(Errc::invalid_argument, fmt::format("'{}' matches {} runs under {}; give more of the id",
                                                   run_id, matches.size(), root.string()));
}

}  // namespace semservo::tasks
