#include "semservo/dashboard/http_util.hpp"

#include <fstream>
#include <sstream>

#include <fmt/format.h>
#include <google/protobuf/util/json_util.h>
#include <boost/url/authority_view.hpp>
#include <boost/url/parse.hpp>
#include <boost/url/url_view.hpp>

namespace semservo::dashboard {

namespace urls = boost::urls;

Reply json_reply(http::status s, const nlohmann::json& j) {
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

std::string proto_json(const google::protobuf::Message& m) {
  std::string out;
  google::protobuf::util::JsonPrintOptions o;
  o.always_print_primitive_fields = true;
  o.preserve_proto_field_names = true;
  (void)google::protobuf::util::MessageToJsonString(m, &out, o);
  return out;
}

http::response<http::string_body> make_response(Reply rep, const Request& req) {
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
  return res;
}

std::optional<Target> parse_target(std::string_view target) {
  auto u = urls::parse_origin_form(target);
  if (!u) return std::nullopt;
  Target t;
  t.path = u->path();
  for (const auto& p : u->params()) t.params.emplace_back(p.key, p.value);
  return t;
}

namespace {

std::string_view trim_ows(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t')) s.remove_suffix(1);
  return s;
}

}  // namespace

std::string cookie_value(std::string_view header, std::string_view name) {
  while (!header.empty()) {
    const auto semi = header.find(';');
    const auto pair = trim_ows(header.substr(0, semi));
    const auto eq = pair.find('=');
    if (eq != std::string_view::npos && trim_ows(pair.substr(0, eq)) == name) {
      auto value = trim_ows(pair.substr(eq + 1));
      if (value.size() >= 2 && value.front() == '"' && value.back() == '"')
        value = value.substr(1, value.size() - 2);
      return std::string(value);
    }
    if (semi == std::string_view::npos) break;
    header.remove_prefix(semi + 1);
  }
  return {};
}

std::string origin_authority(std::string_view origin) {
  auto u = urls::parse_absolute_uri(origin);
  if (!u || !u->has_authority()) return std::string(origin);
  return std::string(u->encoded_authority());
}

std::string host_of(std::string_view host_header) {
  auto a = urls::parse_authority(host_header);
  if (!a) return std::string(host_header);
  return a->host_address();
}

bool is_loopback_host(std::string_view host_header) {
  const auto h = host_of(host_header);
  return h == "127.0.0.1" || h == "localhost" || h == "::1";
}

namespace {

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

}  // namespace

Reply static_file(const std::filesystem::path& web_root, std::string target) {
  if (target == "/" || target.empty()) target = "/index.html";
  if (target.find("..") != std::string::npos || target.find('\\') != std::string::npos ||
      target.find('\0') != std::string::npos) {
    return error_reply(http::status::bad_request, "bad path");
  }
  const auto path = web_root / target.substr(1);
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

}  // namespace semservo::dashboard
