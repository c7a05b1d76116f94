#include "semservo/tasks/run_dir.hpp"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <fstream>

#include <fmt/format.h>

#include "semservo/io/image_file.hpp"

namespace semservo::tasks {

namespace fs = std::filesystem;
using core::Errc;
using core::Error;

namespace {

/// The reason a stream write failed: errno as the failed call left it (ENOSPC, EFBIG, EACCES...).
std::string io_reason(int err) { return err != 0 ? std::strerror(err) : "write failed"; }

}  // namespace

core::Result<RunDir> RunDir::create(const fs::path& root, const std::string& run_id) {
  std::error_code ec;
  fs::create_directories(root, ec);
  if (ec)
    return Error(Errc::unavailable,
                 fmt::format("cannot create runs folder {}: {}", root.string(), ec.message()));
  RunDir d;
  d.path_ = root / run_id;
  if (!fs::create_directory(d.path_, ec) || ec) {
    return Error(Errc::unavailable, fmt::format("cannot create run folder {}: {}", d.path_.string(),
                                                ec ? ec.message() : "already exists"));
  }
  for (const char* sub : {"frames", "plots"}) {
    fs::create_directory(d.path_ / sub, ec);
    if (ec)
      return Error(Errc::unavailable,
                   fmt::format("cannot create {}: {}", (d.path_ / sub).string(), ec.message()));
  }
  return d;
}

core::Status RunDir::write_json(const std::string& name, const nlohmann::json& j) const {
  const fs::path p = path_ / name, tmp = path_ / (name + ".tmp");
  std::error_code ec;
  {
    errno = 0;
    std::ofstream f(tmp);
    if (!f)
      return Error(Errc::unavailable,
                   fmt::format("cannot write {}: {}", p.string(), io_reason(errno)));
    f << j.dump(2) << "\n";
    f.close();  // the last block reaches the disk here: a full disk may only show now
    if (!f) {
      const int err = errno;
      fs::remove(tmp, ec);
      return Error(Errc::unavailable,
                   fmt::format("cannot write {}: {}", p.string(), io_reason(err)));
    }
  }
  fs::rename(tmp, p, ec);  // readers never see a half-written file
  if (ec)
    return Error(Errc::unavailable, fmt::format("cannot write {}: {}", p.string(), ec.message()));
  return {};
}

core::Result<std::string> RunDir::save_frame(const std::string& name, const core::Frame& frame,
                                             const nlohmann::json& extra) {
  std::string safe;
  for (char c : name)
    safe.push_back(
        std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '_' || c == '.' ? c : '_');
  const std::string rel = "frames/" + safe + ".tiff";
  // The io module's frame TIFF: pixel size in the resolution tags, header and extra in the
  // description, read back by io::read_frame_tiff / io::read_tiff_info.
  if (auto st = io::write_frame_tiff((path_ / rel).string(), frame, 0, extra)) return st;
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
    if (name == "iteration")
      out.push_back(r.iteration);
    else if (name == "frame")
      out.push_back(static_cast<double>(r.frame));
    else if (name == "t_s")
      out.push_back(r.t_s);
    else {
      auto it = r.m.find(name);
      out.push_back(it == r.m.end() ? NAN : it->second);
    }
  }
  return out;
}

core::Status IterationLog::write_csv(const std::string& path) const {
  errno = 0;
  std::ofstream f(path);
  if (!f)
    return Error(Errc::unavailable, fmt::format("cannot write {}: {}", path, io_reason(errno)));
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
  f.close();
  if (!f)
    return Error(Errc::unavailable, fmt::format("cannot write {}: {}", path, io_reason(errno)));
  return {};
}

}  // namespace semservo::tasks
