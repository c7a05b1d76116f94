#include "semservo/dashboard/api.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "semservo/auth/permissions.hpp"
#include "semservo/control_server/image_link.hpp"
#include "semservo/dashboard/live_feed.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/runs/placement.hpp"
#include "semservo/runs/run_index.hpp"
#include "semservo/tasks/runner.hpp"

namespace semservo::dashboard {

using json = nlohmann::json;

namespace {

std::map<std::string, tasks::ParamValue> params_of(const json& p) {
  std::map<std::string, tasks::ParamValue> out;
  if (!p.is_object()) return out;
  for (const auto& [k, v] : p.items()) {
    if (v.is_string()) {
      const auto s = v.get<std::string>();
      if (!s.empty()) out[k] = tasks::guess_value(s);
    } else if (v.is_boolean()) {
      out[k] = v.get<bool>();
    } else if (v.is_number_integer()) {
      out[k] = v.get<std::int64_t>();
    } else if (v.is_number()) {
      out[k] = v.get<double>();
    }
  }
  return out;
}

Reply no_runner() {
  return error_reply(http::status::service_unavailable, "this control server has no task runner");
}

}  // namespace

Reply Api::handle(const Request& req, const std::string& peer) {
  try {
    return route(req, peer);
  } catch (const std::exception& e) {
    spdlog::error("dashboard: {} {}: {}", std::string(req.method_string()),
                  std::string(req.target()), e.what());
    return error_reply(http::status::internal_server_error, e.what());
  }
}

std::optional<Reply> Api::screen(const Request& req, const std::string& path,
                                 const std::string& peer) {
  if (!logins_.auth_required()) {
    // Without keys the dashboard is open: refuse host names other than the listen address
    // (a page elsewhere that rebinds its name to this address).
    const std::string host(req[http::field::host]);
    if (!is_loopback_host(host) && host_of(host) != opts_.listen.host) {
      spdlog::warn("dashboard: refused {} from {}: Host '{}'", path, peer, host);
      return error_reply(http::status::forbidden, "unexpected Host header");
    }
  }
  const bool get = req.method() == http::verb::get || req.method() == http::verb::head;
  if (path.rfind("/api/", 0) != 0) {
    if (!get) return error_reply(http::status::method_not_allowed, "static files are GET only");
    return std::nullopt;
  }
  if (req.method() != http::verb::post) return std::nullopt;
  if (auto o = req[http::field::origin];
      !o.empty() && origin_authority(o) != std::string(req[http::field::host])) {
    spdlog::warn("dashboard: refused {} from {}: cross-origin request from {}", path, peer,
                 std::string(o));
    return error_reply(http::status::forbidden, "cross-origin request refused");
  }
  if (std::string(req[http::field::content_type]).rfind("application/json", 0) != 0) {
    return error_reply(http::status::unsupported_media_type,
                       "send the request body as application/json");
  }
  return std::nullopt;
}

Reply Api::route(const Request& req, const std::string& peer) {
  const auto target = parse_target(std::string_view(req.target()));
  if (!target) return error_reply(http::status::bad_request, "bad request target");
  const std::string& path = target->path;
  if (auto r = screen(req, path, peer)) return std::move(*r);
  if (path.rfind("/api/", 0) != 0) return static_file(opts_.web_root, path);
  const bool post = req.method() == http::verb::post;
  const std::string_view cookie(req[http::field::cookie]);
  if (path == "/api/login/challenge" && post) return logins_.challenge();
  if (path == "/api/login" && post) return logins_.login(req.body(), peer);
  if (path == "/api/logout" && post) return logins_.logout(cookie);

  Who w = logins_.identify(cookie);
  const bool get = req.method() == http::verb::get || req.method() == http::verb::head;
  if (path == "/api/session" && get) {
    if (!w.ok)
      return json_reply(http::status::unauthorized,
                        {{"error", "not logged in"}, {"auth_required", true}});
    return json_reply(http::status::ok, {{"auth_required", logins_.auth_required()},
                                         {"key_id", w.key_id},
                                         {"role", std::string(auth::role_name(w.role))}});
  }
  if (!w.ok) {
    spdlog::info("dashboard: {} {} from {}: not logged in", std::string(req.method_string()), path,
                 peer);
    return error_reply(http::status::unauthorized, "not logged in");
  }
  return logged_in_route(req, path, w, peer);
}

Reply Api::logged_in_route(const Request& req, const std::string& path, const Who& w,
                           const std::string& peer) {
  const bool get = req.method() == http::verb::get || req.method() == http::verb::head;
  if (path == "/api/status" && get) return json_reply(http::status::ok, status_json());
  if (path == "/api/frame.jpg" && get) return frame_jpeg(req);
  if (path == "/api/run" && get) return run_record(req);
  if (path == "/api/tasks" && get) {
    if (!runner_) return no_runner();
    return json_reply(http::status::ok, runner_->registry().describe());
  }
  if (req.method() != http::verb::post)
    return error_reply(http::status::not_found,
                       fmt::format("no {} {}", std::string(req.method_string()), path));
  json body;
  try {
    body = req.body().empty() ? json::object() : json::parse(req.body());
  } catch (const json::exception& e) {
    return error_reply(http::status::bad_request,
                       fmt::format("request body is not JSON: {}", e.what()));
  }
  if (!body.is_object())
    return error_reply(http::status::bad_request, "request body must be a JSON object");
  if (!runner_) return no_runner();
  return post_route(path, w, body, peer);
}

Reply Api::post_route(const std::string& path, const Who& w, const json& body,
                      const std::string& peer) {
  if (path == "/api/tasks/start") return start_task(w, body, peer);
  if (path == "/api/tasks/cancel") return cancel_task(w, body, peer);
  if (path == "/api/device") return device(w, body, peer);
  return error_reply(http::status::not_found, fmt::format("no POST {}", path));
}

Reply Api::refused(const Who& w, const v1::Envelope& env, const std::string& peer,
                   const core::Status& st) {
  spdlog::warn("dashboard: refused {} for {} from {}: {}", auth::request_kind(env),
               logins_.who_text(w), peer, st.message());
  return error_reply(http::status::forbidden, st.message());
}

Reply Api::start_task(const Who& w, const json& body, const std::string& peer) {
  net::Envelope env;
  auto* tr = env.mutable_task_request();
  if (!body.contains("task") || !body["task"].is_string())
    return error_reply(http::status::bad_request, "start needs \"task\"");
  tr->set_task(body["task"].get<std::string>());
  if (body.contains("params") && !body["params"].is_object()) {
    return error_reply(http::status::bad_request, "\"params\" must be an object of name: value");
  }
  for (const auto& [k, v] : params_of(body.value("params", json::object())))
    tasks::to_proto(v, (*tr->mutable_params())[k]);
  if (auto st = auth::authorize(w.role, env)) return refused(w, env, peer, st);
  auto r = runner_->start(*tr, fmt::format("dashboard {}", logins_.who_text(w)));
  if (!r) return error_reply(http_status_of(r.error()), r.error().message());
  spdlog::info("dashboard: {} started {} ({})", logins_.who_text(w), r->task(), r->run_id());
  return json_reply(http::status::ok, json::parse(proto_json(*r)));
}

Reply Api::cancel_task(const Who& w, const json& body, const std::string& peer) {
  net::Envelope env;
  env.mutable_cancel_task()->set_run_id(body.value("run_id", std::string()));
  if (auto st = auth::authorize(w.role, env)) return refused(w, env, peer, st);
  if (auto st = runner_->cancel(env.cancel_task().run_id(),
                                fmt::format("dashboard {}", logins_.who_text(w)))) {
    return error_reply(http_status_of(st), st.message());
  }
  return json_reply(http::status::ok, {{"cancel_requested", true}});
}

Reply Api::device(const Who& w, const json& body, const std::string& peer) {
  net::Envelope env;
  auto* c = env.mutable_device_command();
  c->set_device(body.value("device", std::string()));
  c->set_action(body.value("action", std::string("read")));
  c->set_unit(body.value("unit", std::string()));
  c->set_relative(body.value("relative", false));
  if (body.contains("values")) {
    if (!body["values"].is_array())
      return error_reply(http::status::bad_request, "\"values\" must be an array of numbers");
    for (const auto& v : body["values"]) {
      if (!v.is_number())
        return error_reply(http::status::bad_request, "\"values\" must be an array of numbers");
      c->add_values(v.get<double>());
    }
  }
  if (auto st = auth::authorize(w.role, env)) return refused(w, env, peer, st);
  auto r = runner_->device_command(*c);
  if (!r) return error_reply(http_status_of(r.error()), r.error().message());
  return json_reply(http::status::ok, json::parse(proto_json(*r)));
}

json Api::status_json() {
  json j;
  const auto ls = link_.stats();
  j["link"] = {{"connected", ls.connected},
               {"image_server", ls.image_server},
               {"frames_received", ls.frames_received},
               {"frame_rate_hz", ls.frame_rate_hz},
               {"last_error", ls.last_error}};
  j["runs"] = json::array();
  j["devices"] = json::array();
  j["lease"] = nullptr;
  if (runner_) {
    auto st = runner_->status();
    for (const auto& r : st.runs()) j["runs"].push_back(json::parse(proto_json(r)));
    for (const auto& d : runner_->device_status())
      j["devices"].push_back(json::parse(proto_json(d)));
    if (auto h = runner_->lease_holder()) j["lease"] = *h;
  }
  return j;
}

Reply Api::run_record(const Request& req) {
  if (!runner_) return no_runner();
  std::string id;
  if (const auto t = parse_target(std::string_view(req.target()))) {
    for (const auto& [k, v] : t->params)
      if (k == "id") id = v;
  }
  if (id.empty()) return error_reply(http::status::bad_request, "/api/run needs ?id=RUN_ID");
  auto r = runs::find_run(runner_->options().runs_dir, id);
  if (!r) return error_reply(http_status_of(r.error()), r.error().message());
  if (r->run_id != id)  // find_run also takes a unique part of an id: this route wants it whole
    return error_reply(http::status::not_found, fmt::format("no run '{}'", id));
  json j{{"run_id", r->run_id},
         {"params", r->params.is_object() ? r->params.value("params", json::object()) : json()},
         {"summary", r->summary},
         {"placement", nullptr}};
  if (auto p = runs::read_placement(r->path)) j["placement"] = runs::to_json(*p);
  return json_reply(http::status::ok, j);
}

Reply Api::frame_jpeg(const Request& req) {
  bool destripe = false;
  if (const auto t = parse_target(std::string_view(req.target()))) {
    for (const auto& [k, v] : t->params) {
      if (k != "destripe") continue;
      if (v != "0" && v != "1")
        return error_reply(http::status::bad_request, "destripe must be 0 or 1, got '" + v + "'");
      destripe = v == "1";
    }
  }
  auto f = link_.latest();
  if (!f) return error_reply(http::status::service_unavailable, "no frame yet");
  const FrameView v = frame_view(f->image, opts_.max_image_px, destripe);
  Reply r;
  r.body = encode_jpeg(v.img8);
  r.content_type = "image/jpeg";
  r.headers.emplace_back("X-Frame-Sequence", std::to_string(f->header.sequence));
  r.headers.emplace_back("X-Destriped", v.destriped ? "1" : "0");
  if (v.destriped) {
    r.headers.emplace_back("X-Stripe-Std", fmt::format("{:.3f}", v.stripe_std));
    r.headers.emplace_back("X-Rows-Corrected", std::to_string(v.rows_corrected));
  }
  return r;
}

}  // namespace semservo::dashboard
