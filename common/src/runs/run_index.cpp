#include "semservo/runs/run_index.hpp"

#include <algorithm>
#include <fstream>

#include <fmt/format.h>

namespace semservo::runs {

namespace fs = std::filesystem;
using core::Errc;
using core::Error;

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
  std::sort(out.begin(), out.end(),
            [](const auto& a, const auto& b) { return a.run_id > b.run_id; });
  return out;
}

core::Result<RunRecord> find_run(const fs::path& root, const std::string& run_id) {
  if (run_id.empty() || run_id.find('/') != std::string::npos ||
      run_id.find("..") != std::string::npos) {
    return Error(Errc::invalid_argument, fmt::format("'{}' is not a run id", run_id));
  }
  std::vector<RunRecord> matches;
  for (auto& r : list_runs(root)) {
    if (r.run_id == run_id) return r;
    if (r.run_id.find(run_id) != std::string::npos) matches.push_back(std::move(r));
  }
  if (matches.size() == 1) return matches.front();
  if (matches.empty())
    return Error(Errc::not_found, fmt::format("no run '{}' under {}", run_id, root.string()));
  return Error(Errc::invalid_argument,
               fmt::format("'{}' matches {} runs under {}; give more of the id", run_id,
                           matches.size(), root.string()));
}

}  // namespace semservo::runs
