#pragma once
/// The dashboard's HTTP pieces that know nothing of logins, tasks or frames: replies, the
/// request target, headers (Host, Origin, Cookie) and the static page files.
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include <boost/beast/http.hpp>
#include <nlohmann/json.hpp>

#include "semservo/core/error.hpp"

namespace google::protobuf {
class Message;
}

namespace semservo::dashboard {

namespace http = boost::beast::http;
using Request = http::request<http::string_body>;

/// One HTTP answer, built on the worker pool.
struct Reply {
  http::status status = http::status::ok;
  std::string body;
  std::string content_type = "application/json";
  std::vector<std::pair<std::string, std::string>> headers;
};

Reply json_reply(http::status s, const nlohmann::json& j);
/// {"error": why} with status `s`.
Reply error_reply(http::status s, const std::string& why);
/// The HTTP status for a semservo error (bad_request, not_found, conflict, ...).
http::status http_status_of(const core::Error& e);
/// A message as JSON text with every field present and the .proto field names.
std::string proto_json(const google::protobuf::Message& m);

/// The response to `req` carrying `reply` and the headers every answer has (no caching, no
/// framing, no sniffing, a same-origin content security policy).
http::response<http::string_body> make_response(Reply reply, const Request& req);

/// A request target ("origin-form", RFC 9112 3.2.1) read by Boost.URL: the path with its
/// percent-escapes decoded, and the query's parameters, decoded, in order. nullopt: not a
/// valid origin-form target.
struct Target {
  std::string path;
  std::vector<std::pair<std::string, std::string>> params;
};
std::optional<Target> parse_target(std::string_view target);

/// The value of cookie `name` in a Cookie header ("a=1; b=2", RFC 6265 5.4), its optional
/// double quotes removed; empty when absent.
std::string cookie_value(std::string_view header, std::string_view name);

/// "http://host:port" -> "host:port" (the authority an Origin header names); a value that is not
/// a URI (e.g. "null") comes back unchanged.
std::string origin_authority(std::string_view origin);

/// The host of a Host header ("host", "host:port", "[v6]:port"), without port or brackets.
std::string host_of(std::string_view host_header);

/// True when a Host header names this machine by loopback (127.0.0.1, localhost, ::1).
bool is_loopback_host(std::string_view host_header);

/// A page file under `web_root` ("/" = index.html); refuses paths that could leave it.
Reply static_file(const std::filesystem::path& web_root, std::string path);

}  // namespace semservo::dashboard
