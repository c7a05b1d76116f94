#pragma once
/// A run directory: everything one task run leaves behind so it can be inspected and replayed
/// offline: params.json, iterations.csv, frames/*.tiff (with the frame header as metadata),
/// plots/*.png and summary.json.
#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"

namespace semservo::tasks {

/// The frame header as JSON (what a saved TIFF carries in its ImageDescription).
nlohmann::json header_to_json(const core::FrameHeader& h);

/// Writes an 8- or 16-bit TIFF with the pixel size in its resolution tags (pixels per
/// centimetre, which Fiji/ImageJ read as the scale) and `description` as ImageDescription.
core::Status write_tiff(const std::string& path, const core::Frame& frame,
                        const std::string& description);
/// Reads back the ImageDescription tag of a TIFF (tests and `runs show`).
core::Result<std::string> read_tiff_description(const std::string& path);

/// Thread safety: none; one run owns its directory.
class RunDir {
 public:
  /// Creates root/run_id (and frames/, plots/). Fails if it already exists.
  static core::Result<RunDir> create(const std::filesystem::path& root, const std::string& run_id);

  const std::filesystem::path& path() const { return path_; }
  core::Status write_json(const std::string& name, const nlohmann::json& j) const;
  /// Saves frames/<name>.tiff; returns the path relative to the run directory.
  core::Result<std::string> save_frame(const std::string& name, const core::Frame& frame,
                                       const nlohmann::json& extra = {});
  const std::vector<std::string>& frames() const { return frames_; }

 private:
  std::filesystem::path path_;
  std::vector<std::string> frames_;
};

/// Per-iteration rows written as CSV; columns appear in first-seen order.
class IterationLog {
 public:
  void add(std::uint32_t iteration, std::uint64_t frame_sequence, double t_s,
           const std::map<std::string, double>& metrics);
  core::Status write_csv(const std::string& path) const;
  /// Values of one column by row (NaN where a row lacks it); "iteration", "frame", "t_s" too.
  std::vector<double> column(const std::string& name) const;
  const std::vector<std::string>& metric_names() const { return names_; }
  std::size_t size() const { return rows_.size(); }

 private:
  struct Row {
    std::uint32_t iteration;
    std::uint64_t frame;
    double t_s;
    std::map<std::string, double> m;
  };
  std::vector<std::string> names_;
  std::vector<Row> rows_;
};

/// One run as found on disk (for `semservo runs list|show`).
struct RunRecord {
  std::string run_id;
  std::filesystem::path path;
  nlohmann::json summary;  ///< summary.json, or null while the run is going / was killed
  nlohmann::json params;   ///< params.json
};

/// Runs under `root`, newest first. Unreadable entries are reported with a null summary.
std::vector<RunRecord> list_runs(const std::filesystem::path& root);
core::Result<RunRecord> find_run(const std::filesystem::path& root, const std::string& run_id);

}  // namespace semservo::tasks
