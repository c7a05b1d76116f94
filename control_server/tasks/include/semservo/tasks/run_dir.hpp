#pragma once
/// A run directory: everything one task run leaves behind so it can be inspected and replayed
/// offline: params.json, iterations.csv, frames/*.tiff (written by io::write_frame_tiff, with the
/// pixel size and the frame header as metadata), plots/*.png and summary.json. Every write that
/// fails (full disk, no permission) returns an error naming the path and the system's reason.
#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"
#include "semservo/core/frame.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/runs/run_index.hpp"

namespace semservo::tasks {

using io::write_png;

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

/// Reading run directories back (for `semservo runs list|show`) is semservo::runs, which the CLI
/// shares without linking the task runner.
using runs::find_run;
using runs::list_runs;
using runs::RunRecord;

}  // namespace semservo::tasks
