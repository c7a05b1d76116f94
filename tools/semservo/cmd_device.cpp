// semservo status | grab | get | set | sim truth: talking to the control server.
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "cli.hpp"
#include "semservo/client/client.hpp"
#include "semservo/io/image_file.hpp"
#include "semservo/net/convert.hpp"

namespace semservo::cli {
namespace {
using nlohmann::json;

/// The device commands' exit codes: 0 ok, 1 failed, 3 unreachable, 4 rejected, 5 timed out.
int fail(const Context& ctx, const core::Error& e) {
  const int code = exit_code_for(e);
  return report_failure(ctx, e,
                        code == kBusy || code == kCancelled || code == kDenied ? kFailed : code);
}

double value_of(const v1::ParamInfo& p) {
  switch (p.value().kind_case()) {
    case v1::Value::kInteger:
      return static_cast<double>(p.value().integer());
    case v1::Value::kNumber:
      return p.value().number();
    case v1::Value::kFlag:
      return p.value().flag() ? 1 : 0;
    default:
      return 0;
  }
}

json param_json(const v1::ParamInfo& p) {
  json j{{"name", p.name()}, {"value", value_of(p)}, {"unit", p.unit()},
         {"min", p.min()},   {"max", p.max()},       {"description", p.description()}};
  if (p.allowed_size()) j["allowed"] = std::vector<double>(p.allowed().begin(), p.allowed().end());
  return j;
}

std::string range_text(const v1::ParamInfo& p) {
  if (p.allowed_size()) {
    std::string s = "{";
    for (int i = 0; i < p.allowed_size(); ++i)
      s += (i ? ", " : "") + fmt::format("{}", p.allowed(i));
    return s + "}";
  }
  return fmt::format("[{}, {}]", p.min(), p.max());
}

int run_status(Context& ctx) {
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  auto st = (*c)->status();
  if (!st) return fail(ctx, st.error());
  if (ctx.json) {
    std::printf("%s\n", to_json_string(*st, true).c_str());
    return kOk;
  }
  const auto& h = st->last_header();
  std::printf("control server   %s at %s\n", st->software().c_str(), ctx.server.c_str());
  std::printf("image server     %s (%s), reconnects %llu\n", st->image_server().c_str(),
              st->image_server_connected() ? "connected" : "NOT connected",
              static_cast<unsigned long long>(st->reconnects()));
  std::printf(
      "frames           %llu received, %.1f frames/s, last #%llu, %llu dropped for slow clients\n",
      static_cast<unsigned long long>(st->frames_received()), st->frame_rate_hz(),
      static_cast<unsigned long long>(st->last_sequence()),
      static_cast<unsigned long long>(st->frames_dropped()));
  if (st->has_last_header())
    std::printf(
        "last frame       %ux%u %u-bit, pixel %.3f nm, mag %.0f, dwell %.0f ns, focus step %d\n",
        h.width(), h.height(), h.bit_depth(), h.pixel_size_nm(), h.magnification(), h.dwell_ns(),
        h.focus_step());
  for (const auto& t : st->tasks())
    std::printf("task             %s %s state %d %s\n", t.run_id().c_str(), t.task().c_str(),
                t.state(), t.message().c_str());
  return kOk;
}

int run_grab(Context& ctx, const std::string& out, int bits, bool wait_new, int timeout_ms) {
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  auto f = (*c)->grab(wait_new, std::chrono::milliseconds(timeout_ms));
  if (!f) return fail(ctx, f.error());
  if (auto st = io::write_frame_tiff(out, **f, bits)) return fail(ctx, st);
  const auto& h = (*f)->header;
  const int file_bits = bits ? bits : h.bit_depth;
  if (ctx.json) {
    std::printf("%s\n", json{{"ok", true},
                             {"file", out},
                             {"file_bit_depth", file_bits},
                             {"header", io::header_to_json(h)}}
                            .dump()
                            .c_str());
  } else {
    std::printf("saved frame #%llu (%dx%d, %d-bit as %d-bit, pixel %.3f nm, mag %.0f) to %s\n",
                static_cast<unsigned long long>(h.sequence), h.width, h.height, h.bit_depth,
                file_bits, h.pixel_size_nm, h.magnification, out.c_str());
  }
  return kOk;
}

int run_get(Context& ctx, const std::string& name) {
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  std::vector<v1::ParamInfo> ps;
  if (name == "all") {
    auto r = (*c)->get_all_params();
    if (!r) return fail(ctx, r.error());
    ps = std::move(r).value();
  } else {
    auto r = (*c)->get_param(name);
    if (!r) return fail(ctx, r.error());
    ps.push_back(*r);
  }
  if (ctx.json) {
    json arr = json::array();
    for (const auto& p : ps) arr.push_back(param_json(p));
    std::printf("%s\n", (name == "all" ? arr : arr[0]).dump().c_str());
    return kOk;
  }
  for (const auto& p : ps)
    std::printf("%-18s %12g %-5s %-22s %s\n", p.name().c_str(), value_of(p), p.unit().c_str(),
                range_text(p).c_str(), p.description().c_str());
  return kOk;
}

int run_set(Context& ctx, const std::string& name, const std::string& text) {
  double v = 0;
  try {
    std::size_t used = 0;
    v = std::stod(text, &used);
    if (used != text.size()) throw std::invalid_argument(text);
  } catch (const std::exception&) {
    return fail(ctx, core::Error{core::Errc::invalid_argument,
                                 fmt::format("{}: value '{}' is not a number", name, text)});
  }
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  auto r = (*c)->set_param(name, v);
  if (!r) return fail(ctx, r.error());
  if (ctx.json) {
    json j = param_json(r->param());
    j["ok"] = true;
    j["effective_from_sequence"] = r->effective_from_sequence();
    j["settings_generation"] = r->settings_generation();
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf("%s = %g %s (effective from frame #%llu)\n", r->param().name().c_str(),
                value_of(r->param()), r->param().unit().c_str(),
                static_cast<unsigned long long>(r->effective_from_sequence()));
  }
  return kOk;
}

int run_truth(Context& ctx, const std::string& height_map_path,
              const std::vector<double>& drift_at_s) {
  auto c = open_client(ctx);
  if (!c) return fail(ctx, c.error());
  v1::TruthRequest q;
  q.set_height_map(!height_map_path.empty());
  for (double t : drift_at_s) q.add_drift_at_s(t);
  auto r = (*c)->truth(q);
  if (!r) return fail(ctx, r.error());
  auto j = json::parse(r->json(), nullptr, false);
  if (j.is_discarded()) j = json{{"truth", r->json()}};
  if (!height_map_path.empty()) {
    const int w = static_cast<int>(r->height_map_width()),
              h = static_cast<int>(r->height_map_height());
    const std::string& bytes = r->height_map_um();
    if (w <= 0 || h <= 0 || bytes.size() != std::size_t(w) * std::size_t(h) * sizeof(float))
      return fail(
          ctx, core::Error(core::Errc::protocol_error,
                           fmt::format("true height map: {} bytes for {}x{} px (want 4 per pixel)",
                                       bytes.size(), w, h)));
    cv::Mat map(h, w, CV_32F);
    std::memcpy(map.data, bytes.data(), bytes.size());
    const double px_nm = j.value("pixel_size_nm", 0.0);
    if (auto st =
            io::write_float_tiff(height_map_path, map, px_nm,
                                 {{"unit", "um"},
                                  {"quantity", "true top-surface height above the stage reference"},
                                  {"time_s", j.value("time_s", 0.0)}}))
      return fail(ctx, st);
    j["height_map_file"] = height_map_path;
  }
  std::printf("%s\n", ctx.json ? j.dump().c_str() : j.dump(2).c_str());
  return kOk;
}
}  // namespace

void add_device_commands(CLI::App& app, Context& ctx) {
  const char* codes =
      "exit codes: 0 ok, 1 failed, 3 server unreachable, 4 request rejected, 5 timed out";
  auto* status = app.add_subcommand("status", "control-server and image-server status");
  status->footer(codes);
  status->callback([&ctx] { ctx.exit_code = run_status(ctx); });

  auto* grab = app.add_subcommand(
      "grab", "save a frame as TIFF (pixel size in the resolution tags, header as metadata)");
  static std::string out;
  static int bits = 0, timeout_ms = 10000;
  static bool wait_new = false;
  grab->add_option("--out,-o", out, "output TIFF file")->required();
  grab->add_option("--bits", bits, "8 or 16 (default: the frame's own depth)")
      ->check(CLI::IsMember({8, 16}));
  grab->add_flag("--new", wait_new, "wait for a frame scanned after this request");
  grab->add_option("--timeout-ms", timeout_ms, "how long to wait for a frame")
      ->check(CLI::Range(1, 3600000));
  grab->footer(codes);
  grab->callback([&ctx] { ctx.exit_code = run_grab(ctx, out, bits, wait_new, timeout_ms); });

  auto* get = app.add_subcommand("get", "show a SEM parameter, or 'all' with units and ranges");
  static std::string get_name;
  get->add_option("PARAM", get_name, "parameter name or 'all'")->required();
  get->footer(codes);
  get->callback([&ctx] { ctx.exit_code = run_get(ctx, get_name); });

  auto* set = app.add_subcommand("set", "set a SEM parameter (validated against its range)");
  static std::string set_name, set_value;
  set->add_option("PARAM", set_name, "parameter name")->required();
  set->add_option("VALUE", set_value, "new value")->required();
  set->footer(codes);
  set->callback([&ctx] { ctx.exit_code = run_set(ctx, set_name, set_value); });

  auto* sim =
      app.add_subcommand("sim", "simulator queries (only with the image server's --backend sim)");
  sim->require_subcommand(1);
  auto* truth = sim->add_subcommand("truth", "ground truth of the simulated world as JSON");
  truth->add_flag("--json", ctx.json, "print JSON on one line");
  static std::string height_map_path;
  static std::vector<double> drift_at_s;
  truth->add_option("--height-map", height_map_path,
                    "also write the true height map of the current scan (32-bit float TIFF, um)");
  truth->add_option(
      "--drift-at", drift_at_s,
      "also the true drift at these frame times (s of the frames' clock: scan_start_ns / 1e9), "
      "as \"drift_at\" (repeatable)");
  truth->footer(codes);
  truth->callback([&ctx] { ctx.exit_code = run_truth(ctx, height_map_path, drift_at_s); });
}

}  // namespace semservo::cli
