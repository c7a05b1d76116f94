#pragma once
/// The run directories on disk, as `semservo runs list|show` and the tests read them: each run
/// is <root>/<run id>/ with params.json and, once it ended, summary.json (tasks::RunDir writes
/// them). Read-only; shared by the task runner and the CLI.
#include <filesystem>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"

namespace semservo::runs {

/// One run as found on disk.
struct RunRecord {
  std::string run_id;
  std::filesystem::path path;
  nlohmann::json summary;  ///< summary.json, or null while the run is going / was killed
  nlohmann::json params;   ///< params.json
};

/// Runs under `root`, newest first. Unreadable entries are reported with a null summary.
std::vector<RunRecord> list_runs(const std::filesystem::path& root);
/// The run `run_id` names, exactly or as the only run whose id contains it; invalid_argument for
/// an id with '/' or '..' or one matching several runs, not_found for none.
core::Result<RunRecord> find_run(const std::filesystem::path& root, const std::string& run_id);

}  // namespace semservo::runs
