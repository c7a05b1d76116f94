#include "semservo/dashboard/dashboard.hpp"

#include <atomic>
#include <condition_variable>
#include <deque>
#include <fstream>
#include <map>
#include <mutex>
#include <optional>
#include <sstream>
#include <thread>

#include <fmt/format.h>
#include <google/protobuf/util/json_util.h>
#include <spdlog/spdlog.h>
#include <boost/asio/as_tuple.hpp>
#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/thread_pool.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semservo/auth/net_auth.hpp"
#include "semservo/auth/permissions.hpp"
#include "semservo/control_server/image_link.hpp"
#include "semservo/net/convert.hpp"
#include "semservo/net/daemon_config.hpp"
#include "semservo/net/server.hpp"
#include "semservo/tasks/runner.hpp"
#include "semservo/vision/registration.hpp"
#include "semservo/vision/snr.hpp"

namespace semservo::dashboard {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
namespace pb = semservo::v1;
using asio::ip::tcp;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;
constexpr auto kTuple = asio::as_tuple(asio::use_awaitable);

namespace {

const char* kCookie = "semservo_session";
constexpr std::size_t kMaxSessions = 256;
constexpr std::size_t kMaxChallenges = 1024;
constexpr std::size_t kMaxQueuedText = 512;
constexpr std::size_t kMaxHistory = 4000;

std::string proto_json(const google::protobuf::Message& m) {
  std::string out;
  google::protobuf::util::JsonPrintOptions o;
  o.always_print_primitive_fields = true;
  o.preserve_proto_field_names = true;
  (void)google::protobuf::util::MessageToJsonString(m, &out, o);
  return out;
}

std::string trim(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t')) s.remove_suffix(1);
  return std::string(s);
}

std::string cookie_value(std::string_view header, std::string_view name) {
  while (!header.empty()) {
    auto semi = header.find(';');
    auto part = trim(header.substr(0, semi));
    auto eq = part.find('=');
    if (eq != std::string::npos && part.substr(0, eq) == name) return part.substr(eq + 1);
    if (semi == std::string_view::npos) break;
    header.remove_prefix(semi + 1);
  }
  return {};
}

/// "http://host:port" -> "host:port".
std::string origin_authority(std::string_view origin) {
  auto p = origin.find("://");
  if (p == std::string_view::npos) return std::string(origin);
  return std::string(origin.substr(p + 3));
}

bool is_loopback_host(std::string_view host_header) {
  std::string h(host_header);
  if (!h.empty() && h.front() == '[') {
    auto e = h.find(']');
    h = h.substr(1, e == std::string::npos ? std::string::npos : e - 1);
  } else if (auto c = h.rfind(':'); c != std::string::npos) {
    h = h.substr(0, c);
  }
  return h == "127.0.0.1" || h == "localhost" || h == "::1";
}

std::string content_type_of(const std::filesystem::path& p) {
  const auto ext = p.extension().string();
  if (ext == ".html") return "text/html; charset=utf-8";
  if (ext == ".js" || ext == ".mjs") return "text/javascript; charset=utf-8";
  if (ext == ".css") return "text/css; charset=utf-8";
  if (ext == ".json" || ext == ".map") return "application/json";
  if (ext == ".png") return "image/png";
  if (ext == ".svg") return "image/svg+xml";
  if (ext == ".ico") return "image/x-icon";
  return "application/octet-stream";
}

/// One HTTP answer, built on the worker pool.
struct Reply {
  http::status status = http::status::ok;
  std::string body;
  std::string content_type = "application/json";
  std::vector<std::pair<std::string, std::string>> headers;
};

Reply json_reply(http::status s, const json& j) {
  Reply r;
  r.status = s;
  r.body = j.dump();
  return r;
}

Reply error_reply(http::status s, const std::string& why) {
  return json_reply(s, {{"error", why}});
}

http::status http_status_of(const core::Error& e) {
  using core::Errc;
  const auto c = static_cast<Errc>(e.code.value());
  if (e.code.category() != core::make_error_code(Errc::invalid_argument).category()) {
    return http::status::internal_server_error;
  }
  switch (c) {
    case Errc::invalid_argument:
    case Errc::out_of_range:
      return http::status::bad_request;
    case Errc::not_found:
      return http::status::not_found;
    case Errc::unauthenticated:
      return http::status::unauthorized;
    case Errc::permission_denied:
      return http::status::forbidden;
    case Errc::busy:
      return http::status::conflict;
    case Errc::failed_precondition:
      return http::status::precondition_failed;
    case Errc::unavailable:
      return http::status::service_unavailable;
    case Errc::cancelled:
      return http::status::conflict;
    default:
      return http::status::internal_server_error;
  }
}

/// A frame prepared for the browser: metadata (JSON text) and the JPEG that follows it.
struct FrameMsg {
  std::uint64_t sequence = 0;
  std::string meta;
  std::string jpeg;
};

/// Downscales and maps to 8 bits (min-max stretch for 16-bit frames).
cv::Mat display_image(const cv::Mat& src, int max_px, double& scale) {
  scale = std::min(1.0, static_cast<double>(max_px) / std::max(src.cols, src.rows));
  cv::Mat small;
  if (scale < 1.0) {
    cv::resize(src, small, cv::Size(), scale, scale, cv::INTER_AREA);
  } else {
    small = src;
  }
  if (small.depth() == CV_8U) return small;
  cv::Mat out;
  cv::normalize(small, out, 0, 255, cv::NORM_MINMAX, CV_8U);
  return out;
}

std::string encode_jpeg(const cv::Mat& img8) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", img8, buf, {cv::IMWRITE_JPEG_QUALITY, 80});
  return std::string(buf.begin(), buf.end());
}

}  // namespace

struct WsSession {
  explicit WsSession(beast::tcp_stream&& s, std::string tok)
      : ws(std::move(s)),
        wake(ws.get_executor(), Clock::time_point::max()),
        token(std::move(tok)) {}
  websocket::stream<beast::tcp_stream> ws;
  asio::steady_timer wake;
  std::string token;
  std::deque<std::shared_ptr<const std::string>> text;
  std::shared_ptr<const FrameMsg> frame;
  bool closed = false;
  void notify() { wake.cancel(); }
};

struct Dashboard::Impl : std::enable_shared_from_this<Impl> {
  Impl(const Impl&) = delete;
  struct Session {
    std::string key_id;
    auth::Role role = auth::Role::none;
    Clock::time_point expires;
  };
  struct Challenge {
    auth::Bytes nonce;
    Clock::time_point expires;
  };
  struct Who {
    bool ok = false;
    std::string key_id;
    auth::Role role = auth::Role::none;
    std::string token;
  };

  DashboardOptions opts;
  control_server::ImageLink& link;
  tasks::TaskRunner* runner;
  std::unique_ptr<auth::Authenticator> authn;

  std::unique_ptr<asio::io_context> io = std::make_unique<asio::io_context>();
  std::unique_ptr<asio::thread_pool> pool = std::make_unique<asio::thread_pool>(2);
  std::optional<tcp::acceptor> acceptor;
  std::thread io_thread;
  std::uint16_t port = 0;
  bool started = false, stopped = false;

  std::mutex m;  // sessions, challenges, latest frame, history
  std::map<std::string, Session> sessions;
  std::map<std::string, Challenge> challenges;
  std::shared_ptr<const FrameMsg> latest_frame;
  std::string history_run;
  std::deque<std::shared_ptr<const std::string>> history;

  std::vector<std::shared_ptr<WsSession>> ws_sessions;  // io thread only
  std::atomic<int> ws_count{0};
  std::atomic<Clock::rep> demand_until{0};

  int watcher = 0;
  std::thread feeder;
  std::mutex feeder_m;
  std::condition_variable feeder_cv;
  bool feeder_stop = false;

  Impl(DashboardOptions o, control_server::ImageLink& l, tasks::TaskRunner* r)
      : opts(std::move(o)), link(l), runner(r) {
    if (!opts.keys.empty()) authn = std::make_unique<auth::Authenticator>(opts.keys, opts.limits);
  }

  // --- sessions ---------------------------------------------------------------------------
  Who identify(const http::request<http::string_body>& req) {
    Who w;
    if (!authn) {
      w.ok = true;
      w.role = auth::Role::admin;
      return w;
    }
    auto tok = cookie_value(std::string_view(req[http::field::cookie]), kCookie);
    if (tok.empty()) return w;
    std::lock_guard l(m);
    auto it = sessions.find(tok);
    if (it == sessions.end()) return w;
    if (it->second.expires < Clock::now()) {
      sessions.erase(it);
      return w;
    }
    w.ok = true;
    w.key_id = it->second.key_id;
    w.role = it->second.role;
    w.token = tok;
    return w;
  }

  bool token_valid(const std::string& tok) {
    if (!authn) return true;
    std::lock_guard l(m);
    auto it = sessions.find(tok);
    return it != sessions.end() && it->second.expires >= Clock::now();
  }

  std::string who_text(const Who& w) const {
    return authn ? fmt::format("key '{}' ({})", w.key_id, auth::role_name(w.role))
                 : std::string("(no login)");
  }

  // --- HTTP API (worker pool) -------------------------------------------------------------
  Reply handle(const http::request<http::string_body>& req, const std::string& peer) {
    try {
      return route(req, peer);
    } catch (const std::exception& e) {
      spdlog::error("dashboard: {} {}: {}", std::string(req.method_string()),
                    std::string(req.target()), e.what());
      return error_reply(http::status::internal_server_error, e.what());
    }
  }

  Reply route(const http::request<http::string_body>& req, const std::string& peer) {
    std::string target(req.target());
    std::string query;
    if (auto q = target.find('?'); q != std::string::npos) {
      query = target.substr(q + 1);
      target.resize(q);
    }
    const bool get = req.method() == http::verb::get || req.method() == http::verb::head;
    const bool post = req.method() == http::verb::post;
    if (!authn) {
      // Without keys the dashboard is open: refuse host names other than the listen address
      // (a page elsewhere that rebinds its name to this address).
      const std::string host(req[http::field::host]);
      if (!is_loopback_host(host) && host.rfind(opts.listen.host + ":", 0) != 0) {
        spdlog::warn("dashboard: refused {} from {}: Host '{}'", target, peer, host);
        return error_reply(http::status::forbidden, "unexpected Host header");
      }
    }
    if (target.rfind("/api/", 0) != 0) {
      if (!get) return error_reply(http::status::method_not_allowed, "static files are GET only");
      return static_file(target);
    }
    if (post) {
      if (auto o = req[http::field::origin];
          !o.empty() && origin_authority(o) != std::string(req[http::field::host])) {
        spdlog::warn("dashboard: refused {} from {}: cross-origin request from {}", target, peer,
                     std::string(o));
        return error_reply(http::status::forbidden, "cross-origin request refused");
      }
      if (std::string(req[http::field::content_type]).rfind("application/json", 0) != 0) {
        return error_reply(http::status::unsupported_media_type,
                           "send the request body as application/json");
      }
    }
    if (target == "/api/login/challenge" && post) return login_challenge();
    if (target == "/api/login" && post) return login(req, peer);
    if (target == "/api/logout" && post) return logout(req);

    Who w = identify(req);
    if (target == "/api/session" && get) {
      if (!w.ok)
        return json_reply(http::status::unauthorized,
                          {{"error", "not logged in"}, {"auth_required", true}});
      return json_reply(http::status::ok, {{"auth_required", authn != nullptr},
                                           {"key_id", w.key_id},
                                           {"role", std::string(auth::role_name(w.role))}});
    }
    if (!w.ok) {
      spdlog::info("dashboard: {} {} from {}: not logged in", std::string(req.method_string()),
                   target, peer);
      return error_reply(http::status::unauthorized, "not logged in");
    }
    if (target == "/api/status" && get) return json_reply(http::status::ok, status_json());
    if (target == "/api/frame.jpg" && get) return frame_jpeg();
    if (target == "/api/tasks" && get) {
      if (!runner)
        return error_reply(http::status::service_unavailable,
                           "this control server has no task runner");
      return json_reply(http::status::ok, runner->registry().describe());
    }
    if (!post)
      return error_reply(http::status::not_found,
                         fmt::format("no {} {}", std::string(req.method_string()), target));
    json body;
    try {
      body = req.body().empty() ? json::object() : json::parse(req.body());
    } catch (const json::exception& e) {
      return error_reply(http::status::bad_request,
                         fmt::format("request body is not JSON: {}", e.what()));
    }
    if (!body.is_object())
      return error_reply(http::status::bad_request, "request body must be a JSON object");
    if (!runner)
      return error_reply(http::status::service_unavailable,
                         "this control server has no task runner");
    if (target == "/api/tasks/start") return start_task(w, body, peer);
    if (target == "/api/tasks/cancel") return cancel_task(w, body, peer);
    if (target == "/api/device") return device(w, body, peer);
    return error_reply(http::status::not_found, fmt::format("no POST {}", target));
  }

  Reply refused(const Who& w, const net::Envelope& env, const std::string& peer,
                const core::Status& st) {
    spdlog::warn("dashboard: refused {} for {} from {}: {}", auth::request_kind(env), who_text(w),
                 peer, st.message());
    return error_reply(http::status::forbidden, st.message());
  }

  Reply static_file(std::string target) {
    if (target == "/" || target.empty()) target = "/index.html";
    if (target.find("..") != std::string::npos || target.find('\\') != std::string::npos ||
        target.find('\0') != std::string::npos) {
      return error_reply(http::status::bad_request, "bad path");
    }
    const auto path = opts.web_root / target.substr(1);
    std::ifstream in(path, std::ios::binary);
    if (!in || !std::filesystem::is_regular_file(path)) {
      return error_reply(http::status::not_found, fmt::format("no file {}", target));
    }
    Reply r;
    std::ostringstream ss;
    ss << in.rdbuf();
    r.body = ss.str();
    r.content_type = content_type_of(path);
    return r;
  }

  Reply login_challenge() {
    if (!authn) return json_reply(http::status::ok, {{"auth_required", false}});
    auto nonce = authn->make_challenge();
    auto hex = auth::to_hex(nonce);
    std::lock_guard l(m);
    const auto now = Clock::now();
    std::erase_if(challenges, [&](const auto& kv) { return kv.second.expires < now; });
    if (challenges.size() >= kMaxChallenges) challenges.erase(challenges.begin());
    challenges[hex] = {std::move(nonce), now + opts.challenge_ttl};
    return json_reply(http::status::ok, {{"auth_required", true}, {"nonce", hex}});
  }

  Reply login(const http::request<http::string_body>& req, const std::string& peer) {
    if (!authn) return json_reply(http::status::ok, {{"auth_required", false}, {"role", "admin"}});
    json b;
    try {
      b = json::parse(req.body());
    } catch (const json::exception&) {
      return error_reply(http::status::bad_request,
                         "login body must be JSON {key_id, nonce, client_nonce, proof}");
    }
    auto field = [&](const char* k) {
      return b.is_object() && b.contains(k) && b[k].is_string() ? b[k].get<std::string>()
                                                                : std::string();
    };
    const auto key_id = field("key_id"), nonce_hex = field("nonce");
    auto client_nonce = auth::from_hex(field("client_nonce"));
    auto proof = auth::from_hex(field("proof"));
    if (key_id.empty() || nonce_hex.empty() || !client_nonce || !proof ||
        client_nonce->size() < 16) {
      return error_reply(
          http::status::bad_request,
          "login needs key_id, nonce, client_nonce (>= 16 bytes hex) and proof (hex)");
    }
    auth::Bytes nonce;
    {
      std::lock_guard l(m);
      auto it = challenges.find(nonce_hex);
      if (it == challenges.end() || it->second.expires < Clock::now()) {
        if (it != challenges.end()) challenges.erase(it);
        return error_reply(http::status::unauthorized,
                           "the login challenge expired or was already used; try again");
      }
      nonce = std::move(it->second.nonce);
      challenges.erase(it);
    }
    auto role = authn->verify(peer, nonce, key_id, *client_nonce, *proof);
    if (!role) {
      spdlog::warn("dashboard: refused login for key id '{}' from {}: {}", key_id, peer,
                   role.error().message());
      auto r = error_reply(role.error().code == core::Errc::busy ? http::status::too_many_requests
                                                                 : http::status::unauthorized,
                           role.error().message());
      return r;
    }
    const auto token = auth::to_hex(auth::random_bytes(32));
    {
      std::lock_guard l(m);
      const auto now = Clock::now();
      std::erase_if(sessions, [&](const auto& kv) { return kv.second.expires < now; });
      if (sessions.size() >= kMaxSessions) {
        auto oldest = std::min_element(
            sessions.begin(), sessions.end(),
            [](const auto& a, const auto& b) { return a.second.expires < b.second.expires; });
        sessions.erase(oldest);
      }
      sessions[token] = {key_id, *role, now + opts.session_ttl};
    }
    spdlog::info("dashboard: key '{}' logged in from {} as {}", key_id, peer,
                 auth::role_name(*role));
    auto r = json_reply(http::status::ok,
                        {{"key_id", key_id}, {"role", std::string(auth::role_name(*role))}});
    r.headers.emplace_back(
        "Set-Cookie", fmt::format("{}={}; Path=/; HttpOnly; SameSite=Strict; Max-Age={}", kCookie,
                                  token, opts.session_ttl.count()));
    return r;
  }

  Reply logout(const http::request<http::string_body>& req) {
    auto tok = cookie_value(std::string_view(req[http::field::cookie]), kCookie);
    if (!tok.empty()) {
      std::lock_guard l(m);
      sessions.erase(tok);
    }
    auto r = json_reply(http::status::ok, {{"logged_out", true}});
    r.headers.emplace_back(
        "Set-Cookie", fmt::format("{}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0", kCookie));
    return r;
  }

  static std::map<std::string, tasks::ParamValue> params_of(const json& p) {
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

  Reply start_task(const Who& w, const json& body, const std::string& peer) {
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
    auto r = runner->start(*tr, fmt::format("dashboard {}", who_text(w)));
    if (!r) return error_reply(http_status_of(r.error()), r.error().message());
    spdlog::info("dashboard: {} started {} ({})", who_text(w), r->task(), r->run_id());
    return json_reply(http::status::ok, json::parse(proto_json(*r)));
  }

  Reply cancel_task(const Who& w, const json& body, const std::string& peer) {
    net::Envelope env;
    env.mutable_cancel_task()->set_run_id(body.value("run_id", std::string()));
    if (auto st = auth::authorize(w.role, env)) return refused(w, env, peer, st);
    if (auto st =
            runner->cancel(env.cancel_task().run_id(), fmt::format("dashboard {}", who_text(w)))) {
      return error_reply(http_status_of(st), st.message());
    }
    return json_reply(http::status::ok, {{"cancel_requested", true}});
  }

  Reply device(const Who& w, const json& body, const std::string& peer) {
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
    auto r = runner->device_command(*c);
    if (!r) return error_reply(http_status_of(r.error()), r.error().message());
    return json_reply(http::status::ok, json::parse(proto_json(*r)));
  }

  json status_json() {
    json j;
    const auto ls = link.stats();
    j["link"] = {{"connected", ls.connected},
                 {"image_server", ls.image_server},
                 {"frames_received", ls.frames_received},
                 {"frame_rate_hz", ls.frame_rate_hz},
                 {"last_error", ls.last_error}};
    j["runs"] = json::array();
    j["devices"] = json::array();
    j["lease"] = nullptr;
    if (runner) {
      auto st = runner->status();
      for (const auto& r : st.runs()) j["runs"].push_back(json::parse(proto_json(r)));
      for (const auto& d : runner->device_status())
        j["devices"].push_back(json::parse(proto_json(d)));
      if (auto h = runner->lease_holder()) j["lease"] = *h;
    }
    return j;
  }

  Reply frame_jpeg() {
    auto f = link.latest();
    if (!f) return error_reply(http::status::service_unavailable, "no frame yet");
    double scale = 1;
    Reply r;
    r.body = encode_jpeg(display_image(f->image, opts.max_image_px, scale));
    r.content_type = "image/jpeg";
    r.headers.emplace_back("X-Frame-Sequence", std::to_string(f->header.sequence));
    return r;
  }

  // --- live feed (feeder thread) ------------------------------------------------------------
  void feed() {
    vision::PhaseCorrelator pc;
    cv::Mat prev;
    std::uint64_t last_seq = 0;
    double total_dx_nm = 0, total_dy_nm = 0;
    auto next_status = Clock::now();
    std::deque<Clock::time_point> sent;  // for the measured update rate
    const auto period = std::chrono::duration_cast<Clock::duration>(
        std::chrono::duration<double>(1.0 / std::max(0.1, opts.max_fps)));
    while (true) {
      {
        std::unique_lock l(feeder_m);
        if (feeder_stop) return;
      }
      const auto now = Clock::now();
      const bool wanted = ws_count.load() > 0;
      if (wanted && now >= next_status) {
        next_status = now + std::chrono::seconds(1);
        auto msg = std::make_shared<const std::string>(
            json{{"type", "status"}, {"data", status_json()}}.dump());
        asio::post(*io, [self = shared_from_this(), msg] { self->broadcast_text(msg, false); });
      }
      if (!wanted) {
        std::unique_lock l(feeder_m);
        feeder_cv.wait_for(l, std::chrono::milliseconds(200), [&] { return feeder_stop; });
        continue;
      }
      auto f = link.wait_for_frame(last_seq, 0, std::chrono::milliseconds(200));
      if (!f) {
        if (f.error().code != core::Errc::timeout) {
          std::unique_lock l(feeder_m);
          feeder_cv.wait_for(l, std::chrono::milliseconds(200), [&] { return feeder_stop; });
        }
        continue;
      }
      const auto& frame = **f;
      last_seq = frame.header.sequence;
      const auto t0 = Clock::now();
      try {
        double scale = 1;
        cv::Mat small = display_image(frame.image, opts.max_image_px, scale);
        json meta = {{"type", "frame"},
                     {"seq", frame.header.sequence},
                     {"width", small.cols},
                     {"height", small.rows},
                     {"src_width", frame.header.width},
                     {"src_height", frame.header.height},
                     {"bit_depth", frame.header.bit_depth},
                     {"pixel_size_nm", frame.header.pixel_size_nm},
                     {"magnification", frame.header.magnification},
                     {"focus_step", frame.header.focus_step}};
        auto snr = vision::estimate_snr(frame.image);
        meta["snr_db"] = snr.snr_db;
        meta["snr_method"] = snr.method;
        json shift = {{"ok", false}};
        if (!prev.empty() && prev.size() == small.size()) {
          auto reg = pc.estimate(prev, small);
          if (reg.ok) {
            const double px_nm = frame.header.pixel_size_nm;
            const double dx = reg.dx_px / scale, dy = reg.dy_px / scale;
            total_dx_nm += dx * px_nm;
            total_dy_nm += dy * px_nm;
            shift = {{"ok", true},
                     {"dx_px", dx},
                     {"dy_px", dy},
                     {"dx_nm", dx * px_nm},
                     {"dy_nm", dy * px_nm}};
          } else {
            shift["reason"] = reg.reason;
          }
        } else {
          total_dx_nm = total_dy_nm = 0;
        }
        prev = small.clone();
        meta["shift"] = shift;
        meta["drift_total_nm"] = {total_dx_nm, total_dy_nm};
        sent.push_back(Clock::now());
        while (sent.size() > 1 && sent.front() < sent.back() - std::chrono::seconds(5))
          sent.pop_front();
        const double span = std::chrono::duration<double>(sent.back() - sent.front()).count();
        meta["update_hz"] = span > 0 ? (sent.size() - 1) / span : 0.0;
        meta["link_hz"] = link.stats().frame_rate_hz;
        auto msg = std::make_shared<FrameMsg>();
        msg->sequence = frame.header.sequence;
        msg->jpeg = encode_jpeg(small);
        meta["process_ms"] = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
        msg->meta = meta.dump();
        std::shared_ptr<const FrameMsg> cmsg = std::move(msg);
        {
          std::lock_guard l(m);
          latest_frame = cmsg;
        }
        asio::post(*io, [self = shared_from_this(), cmsg] {
          for (auto& s : self->ws_sessions) {
            s->frame = cmsg;
            s->notify();
          }
        });
      } catch (const std::exception& e) {
        spdlog::warn("dashboard: frame #{}: {}", frame.header.sequence, e.what());
      }
      const auto until = t0 + period;
      std::unique_lock l(feeder_m);
      feeder_cv.wait_until(l, until, [&] { return feeder_stop; });
    }
  }

  void on_task_event(const pb::Envelope& e) {
    std::string data;
    std::string run_id;
    const bool result = e.has_task_result();
    if (result) {
      data = R"({"type":"result","data":)" + proto_json(e.task_result()) + "}";
      run_id = e.task_result().run_id();
    } else if (e.has_task_progress()) {
      data = R"({"type":"progress","data":)" + proto_json(e.task_progress()) + "}";
      run_id = e.task_progress().run_id();
    } else {
      return;
    }
    auto msg = std::make_shared<const std::string>(std::move(data));
    {
      std::lock_guard l(m);
      if (run_id != history_run) {
        history_run = run_id;
        history.clear();
      }
      history.push_back(msg);
      if (history.size() > kMaxHistory) history.pop_front();
    }
    asio::post(*io, [self = shared_from_this(), msg] { self->broadcast_text(msg, true); });
  }

  // --- network thread -----------------------------------------------------------------------
  void broadcast_text(const std::shared_ptr<const std::string>& msg, bool keep_all) {
    for (auto& s : ws_sessions) {
      if (!keep_all) {
        // Status snapshots supersede each other: keep only the newest queued.
        std::erase_if(s->text,
                      [](const auto& t) { return t->rfind(R"({"type":"status")", 0) == 0; });
      }
      s->text.push_back(msg);
      while (s->text.size() > kMaxQueuedText) s->text.pop_front();
      s->notify();
    }
    // Sessions whose login expired or was logged out are closed.
    for (auto& s : ws_sessions) {
      if (!s->closed && !token_valid(s->token)) {
        s->closed = true;
        beast::error_code ec;
        s->ws.next_layer().socket().close(ec);
        s->notify();
      }
    }
  }

  asio::awaitable<void> accept_loop() {
    while (true) {
      auto [ec, sock] = co_await acceptor->async_accept(kTuple);
      if (ec) {
        if (ec == asio::error::operation_aborted || !acceptor->is_open()) co_return;
        continue;
      }
      asio::co_spawn(*io, serve(std::move(sock)), asio::detached);
    }
  }

  /// Answers one request of a peer refused by protected mode with 403 and the reason.
  asio::awaitable<void> refuse_remote(tcp::socket sock) {
    beast::tcp_stream stream(std::move(sock));
    stream.expires_after(std::chrono::seconds(5));
    beast::flat_buffer buf;
    http::request<http::string_body> req;
    auto [ec, n] = co_await http::async_read(stream, buf, req, kTuple);
    if (ec) co_return;
    http::response<http::string_body> res{http::status::forbidden, req.version()};
    res.set(http::field::content_type, "text/plain; charset=utf-8");
    res.body() =
        "refused: this dashboard runs in protected mode (no [auth] credentials configured), so it "
        "serves only "
        "browsers on its own machine (loopback); configure [auth] credentials to allow remote "
        "ones\n";
    res.keep_alive(false);
    res.prepare_payload();
    auto [wec, wn] = co_await http::async_write(stream, res, kTuple);
    (void)wec;
  }

  // The coroutines below capture `this` raw: stop() destroys every suspended one before the
  // Impl goes. No temporary with a destructor appears inside a co_await expression (GCC 12
  // destroys such temporaries twice).
  asio::awaitable<void> serve(tcp::socket sock) {
    beast::error_code pec;
    const auto ep = sock.remote_endpoint(pec);
    const std::string peer = pec ? std::string("?") : ep.address().to_string();
    if (!authn && !opts.insecure_no_auth && (pec || !net::is_loopback(ep.address()))) {
      spdlog::warn(
          "dashboard: protected mode: refusing {}: not a loopback address and no [auth] "
          "credentials",
          peer);
      co_await refuse_remote(std::move(sock));
      co_return;
    }
    beast::tcp_stream stream(std::move(sock));
    beast::flat_buffer buf;
    try {
      while (true) {
        stream.expires_after(std::chrono::seconds(60));
        http::request_parser<http::string_body> parser;
        parser.body_limit(64 * 1024);
        parser.header_limit(16 * 1024);
        auto [ec, n] = co_await http::async_read(stream, buf, parser, kTuple);
        if (ec) break;
        auto req = parser.release();
        if (websocket::is_upgrade(req)) {
          co_await websocket_session(stream, req, peer);
          co_return;
        }
        // Work that may block (devices, the runner, files, JPEG) runs on the pool.
        auto work = [this, &req, &peer]() -> asio::awaitable<Reply> {
          co_return handle(req, peer);
        };
        Reply rep = co_await asio::co_spawn(*pool, work, asio::use_awaitable);
        http::response<http::string_body> res{rep.status, req.version()};
        res.set(http::field::server, "semservo-dashboard");
        res.set(http::field::content_type, rep.content_type);
        res.set(http::field::cache_control, "no-store");
        res.set("X-Content-Type-Options", "nosniff");
        res.set("X-Frame-Options", "DENY");
        res.set("Referrer-Policy", "no-referrer");
        res.set("Content-Security-Policy",
                "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
                "connect-src 'self'; frame-ancestors 'none'");
        for (const auto& [k, v] : rep.headers) res.insert(k, v);
        res.keep_alive(req.keep_alive());
        if (req.method() != http::verb::head) res.body() = std::move(rep.body);
        res.prepare_payload();
        auto [wec, wn] = co_await http::async_write(stream, res, kTuple);
        if (wec || !res.keep_alive()) break;
      }
    } catch (const std::exception& e) {
      spdlog::warn("dashboard: connection from {}: {}", peer, e.what());
    }
    beast::error_code ec;
    stream.socket().shutdown(tcp::socket::shutdown_send, ec);
  }

  asio::awaitable<void> websocket_session(beast::tcp_stream& stream,
                                          const http::request<http::string_body>& req,
                                          const std::string& peer) {
    auto reject = [&](http::status st, const std::string& why) -> asio::awaitable<void> {
      http::response<http::string_body> res{st, req.version()};
      res.set(http::field::content_type, "application/json");
      res.body() = json{{"error", why}}.dump();
      res.keep_alive(false);
      res.prepare_payload();
      co_await http::async_write(stream, res, kTuple);
    };
    if (auto o = req[http::field::origin];
        !o.empty() && origin_authority(o) != std::string(req[http::field::host])) {
      spdlog::warn("dashboard: refused WebSocket from {}: cross-origin ({})", peer, std::string(o));
      const std::string why = "cross-origin WebSocket refused";
      co_await reject(http::status::forbidden, why);
      co_return;
    }
    if (req.target() != "/ws") {
      const std::string why = "the WebSocket is at /ws";
      co_await reject(http::status::not_found, why);
      co_return;
    }
    Who w = identify(req);
    if (!w.ok) {
      spdlog::info("dashboard: WebSocket from {}: not logged in", peer);
      const std::string why = "not logged in";
      co_await reject(http::status::unauthorized, why);
      co_return;
    }
    stream.expires_never();
    auto s = std::make_shared<WsSession>(std::move(stream), w.token);
    s->ws.set_option(websocket::stream_base::timeout::suggested(beast::role_type::server));
    s->ws.read_message_max(4096);
    auto [aec] = co_await s->ws.async_accept(req, kTuple);
    if (aec) co_return;
    ws_sessions.push_back(s);
    ++ws_count;
    feeder_cv.notify_all();
    {
      json hello = {{"type", "hello"},
                    {"key_id", w.key_id},
                    {"role", std::string(auth::role_name(w.role))},
                    {"auth_required", authn != nullptr}};
      s->text.push_back(std::make_shared<const std::string>(hello.dump()));
      std::lock_guard l(m);
      for (const auto& h : history) s->text.push_back(h);
      if (latest_frame) s->frame = latest_frame;
    }
    asio::co_spawn(*io, ws_writer(s), asio::detached);
    beast::flat_buffer buf;
    while (true) {
      auto [ec, n] = co_await s->ws.async_read(buf, kTuple);
      if (ec) break;
      buf.consume(buf.size());  // the page sends nothing the server needs; control is HTTP
    }
    s->closed = true;
    s->notify();
    std::erase(ws_sessions, s);
    --ws_count;
  }

  asio::awaitable<void> ws_writer(std::shared_ptr<WsSession> s) {
    while (!s->closed) {
      if (!s->text.empty()) {
        auto msg = s->text.front();
        s->text.pop_front();
        s->ws.text(true);
        auto [ec, n] = co_await s->ws.async_write(asio::buffer(*msg), kTuple);
        if (ec) break;
        continue;
      }
      if (s->frame) {
        auto f = std::move(s->frame);
        s->frame.reset();
        s->ws.text(true);
        auto [ec, n] = co_await s->ws.async_write(asio::buffer(f->meta), kTuple);
        if (ec) break;
        s->ws.binary(true);
        auto [ec2, n2] = co_await s->ws.async_write(asio::buffer(f->jpeg), kTuple);
        if (ec2) break;
        continue;
      }
      s->wake.expires_at(Clock::time_point::max());
      co_await s->wake.async_wait(kTuple);
    }
    s->closed = true;
    beast::error_code ec;
    s->ws.next_layer().socket().close(ec);
  }
};

std::filesystem::path default_web_root() { return SEMSERVO_DASHBOARD_WEB_ROOT; }

core::Result<std::optional<DashboardOptions>> load_dashboard_options(const config::Config& cfg) {
  DashboardOptions o;
  o.web_root = default_web_root();
  if (cfg.dashboard.listen.empty()) return std::optional<DashboardOptions>();
  auto ep = net::endpoint_of(cfg, "dashboard", "listen", cfg.dashboard.listen);
  if (!ep) return ep.error();
  o.listen = *ep;
  if (!cfg.dashboard.web_root.empty()) o.web_root = cfg.dashboard.web_root;
  if (!cfg.auth.credentials.empty()) {
    auto keys = auth::load_key_file(cfg.auth.credentials);
    if (!keys) return keys.error();
    o.keys = std::move(*keys);
    o.limits = auth::rate_limits(cfg.auth);
  }
  return std::optional<DashboardOptions>(std::move(o));
}

Dashboard::Dashboard(DashboardOptions options, control_server::ImageLink& link,
                     tasks::TaskRunner* runner)
    : impl_(std::make_shared<Impl>(std::move(options), link, runner)) {}

Dashboard::~Dashboard() { stop(); }

std::uint16_t Dashboard::port() const { return impl_->port; }

core::Result<std::uint16_t> Dashboard::start() {
  auto& d = *impl_;
  if (d.started) return d.port;
  if (d.opts.web_root.empty() ||
      !std::filesystem::is_regular_file(d.opts.web_root / "index.html")) {
    return core::Error(
        core::Errc::not_found,
        fmt::format("dashboard: no page at '{}' (index.html missing; build the dashboard target "
                    "or set [dashboard] web_root)",
                    d.opts.web_root.string()));
  }
  boost::system::error_code ec;
  auto addr = asio::ip::make_address(d.opts.listen.host, ec);
  if (ec)
    return core::Error(core::Errc::invalid_argument,
                       fmt::format("dashboard: bad address '{}'", d.opts.listen.host));
  if (!d.authn && !d.opts.insecure_no_auth && !net::is_loopback(addr)) {
    return core::Error(
        core::Errc::failed_precondition,
        fmt::format("dashboard: refusing to listen on {} without authentication: every browser "
                    "would be admin. Configure [auth] credentials, listen on 127.0.0.1, or pass "
                    "--insecure-no-auth",
                    d.opts.listen.str()));
  }
  tcp::endpoint ep(addr, d.opts.listen.port);
  d.acceptor.emplace(*d.io);
  d.acceptor->open(ep.protocol(), ec);
  if (!ec) d.acceptor->set_option(asio::socket_base::reuse_address(true), ec);
  if (!ec) d.acceptor->bind(ep, ec);
  if (!ec) d.acceptor->listen(asio::socket_base::max_listen_connections, ec);
  if (ec) {
    return core::Error(core::Errc::unavailable, fmt::format("dashboard: cannot listen on {}: {}",
                                                            d.opts.listen.str(), ec.message()));
  }
  d.port = d.acceptor->local_endpoint().port();
  if (!d.opts.port_file.empty()) {
    if (auto st = net::write_port_file(d.opts.port_file, d.port)) return st;
  }
  if (d.runner) {
    std::weak_ptr<Impl> weak = impl_;
    d.watcher = d.runner->watch([weak](const pb::Envelope& e) {
      if (auto s = weak.lock()) s->on_task_event(e);
    });
  }
  asio::co_spawn(*d.io, d.accept_loop(), asio::detached);
  d.io_thread = std::thread([&d] {
    auto guard = asio::make_work_guard(*d.io);
    d.io->run();
  });
  d.feeder = std::thread([&d] { d.feed(); });
  d.started = true;
  if (!d.authn && d.opts.insecure_no_auth) {
    spdlog::warn(
        "dashboard: --insecure-no-auth: no [auth] credentials; anyone who reaches {} may operate",
        d.opts.listen.host);
  } else if (!d.authn) {
    spdlog::warn(
        "dashboard: protected mode: no [auth] credentials, so only loopback browsers are served "
        "(as admin)");
  }
  spdlog::info("dashboard on http://{}:{}/ (page from {})", d.opts.listen.host, d.port,
               d.opts.web_root.string());
  return d.port;
}

void Dashboard::stop() {
  auto& d = *impl_;
  if (!d.started || d.stopped) return;
  d.stopped = true;
  if (d.runner) d.runner->unwatch(d.watcher);
  {
    std::lock_guard l(d.feeder_m);
    d.feeder_stop = true;
  }
  d.feeder_cv.notify_all();
  if (d.feeder.joinable()) d.feeder.join();
  asio::post(*d.io, [&d] {
    boost::system::error_code ec;
    d.acceptor->close(ec);
    for (auto& s : d.ws_sessions) {
      s->closed = true;
      s->ws.next_layer().socket().close(ec);
      s->notify();
    }
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  d.io->stop();
  if (d.io_thread.joinable()) d.io_thread.join();
  // Requests still queued for the pool are dropped with it; their coroutines resume on the
  // stopped context, so the pool goes before the context. Destroying the context then destroys
  // every coroutine still suspended on it, after the I/O objects that live outside them.
  d.pool->stop();
  d.pool->join();
  d.pool.reset();
  d.ws_sessions.clear();
  d.acceptor.reset();
  d.io.reset();
}

}  // namespace semservo::dashboard
