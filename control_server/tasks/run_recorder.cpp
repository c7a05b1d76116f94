#include "run_recorder.hpp"

#include <cmath>
#include <ctime>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

namespace semservo::tasks {

namespace fs = std::filesystem;

namespace {

std::string iso_utc(std::chrono::system_clock::time_point t) {
  std::time_t tt = std::chrono::system_clock::to_time_t(t);
  std::tm tm{};
  gmtime_r(&tt, &tm);
  char buf[32];
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

}  // namespace

core::Status RunRecorder::write_params(const std::string& requested_by,
                                       const std::string& software) const {
  nlohmann::json pj = {{"run_id", run_.id},
                       {"task", run_.info.name},
                       {"description", run_.info.description},
                       {"moves_hardware", run_.info.moves_hardware},
                       {"params", run_.params.to_json()},
                       {"requested_by", requested_by},
                       {"started", iso_utc(run_.started)},
                       {"software", software}};
  return run_.dir.write_json("params.json", pj);
}

void RunRecorder::record(const TaskContext& ctx, RunState& outcome) {
  outcome_ = &outcome;
  write_iterations(ctx);
  write_plots(ctx);
  wall_s_ = ctx.elapsed_s();
  write_summary(ctx);
  outcome_ = nullptr;
}

void RunRecorder::write_failed(const core::Status& error) {
  if (!outcome_->fail_on_write(error)) notes_.push_back(error.message());
}

void RunRecorder::write_iterations(const TaskContext& ctx) {
  if (ctx.log().size() == 0) return;
  if (auto e = ctx.log().write_csv((run_.dir.path() / "iterations.csv").string())) write_failed(e);
}

std::vector<PlotRequest> RunRecorder::plot_requests(const TaskContext& ctx) const {
  std::vector<PlotRequest> reqs = ctx.plots();
  if (!reqs.empty()) return reqs;
  for (const auto& name : ctx.log().metric_names()) {
    if (reqs.size() >= 8) break;
    reqs.push_back({name,
                    fmt::format("{}: {}", run_.info.name, name),
                    "iteration",
                    {name},
                    "iteration",
                    name,
                    {}});
  }
  return reqs;
}

void RunRecorder::write_plots(const TaskContext& ctx) {
  if (ctx.log().size() == 0) return;
  for (const auto& pr : plot_requests(ctx)) {
    std::vector<PlotSeries> series;
    auto xs = ctx.log().column(pr.x);
    for (const auto& y : pr.y) series.push_back({y, xs, ctx.log().column(y), xs.size() <= 60});
    PlotOptions po{pr.title,  pr.x_label.empty() ? pr.x : pr.x_label, pr.y_label, 800, 500,
                   pr.h_lines};
    const std::string rel = "plots/" + pr.file + ".png";
    if (auto e = write_plot_png((run_.dir.path() / rel).string(), series, po))
      write_failed(e);
    else
      plots_.push_back(rel);
  }
}

nlohmann::json RunRecorder::summary(const TaskContext& ctx) const {
  const RunState& o = *outcome_;
  nlohmann::json summary = {
      {"run_id", run_.id},
      {"task", run_.info.name},
      {"state", o.name()},
      {"status", {{"code", semservo::v1::Code_Name(o.code())}, {"reason", o.reason()}}},
      {"metrics", ctx.metrics()},
      {"info", ctx.info()},
      {"frames_used", ctx.frames_used()},
      {"iterations", ctx.log().size()},
      {"wall_s", wall_s_},
      {"started", iso_utc(run_.started)},
      {"finished", iso_utc(std::chrono::system_clock::now())},
      {"params", run_.params.to_json()},
      {"frames", run_.dir.frames()},
      {"plots", plots_},
      {"notes", notes_}};
  for (auto& [k, v] : summary["metrics"].items()) {
    if (v.is_number_float() && !std::isfinite(v.get<double>())) v = nullptr;
  }
  return summary;
}

void RunRecorder::write_summary(const TaskContext& ctx) {
  if (auto e = run_.dir.write_json("summary.json", summary(ctx))) {
    spdlog::warn("run {}: {}", run_.id, e.message());
    write_failed(e);
  }
}

}  // namespace semservo::tasks
