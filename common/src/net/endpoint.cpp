#include "semservo/net/endpoint.hpp"

#include <charconv>
#include <cstdio>
#include <fstream>

#include <fmt/format.h>

namespace semservo::net {
using core::Errc;

core::Result<Endpoint> parse_endpoint(std::string_view text) {
  const auto bad = [&](const char* why) {
    return core::Error{Errc::invalid_argument,
                       fmt::format("endpoint '{}': {} (expected HOST:PORT)", text, why)};
  };
  const auto colon = text.rfind(':');
  if (colon == std::string_view::npos) return bad("no port");
  std::string_view host = text.substr(0, colon);
  const std::string_view port_s = text.substr(colon + 1);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']')
    host = host.substr(1, host.size() - 2);
  unsigned port = 0;
  auto [p, ec] = std::from_chars(port_s.data(), port_s.data() + port_s.size(), port);
  if (port_s.empty() || ec != std::errc{} || p != port_s.data() + port_s.size() || port > 65535)
    return bad("port is not a number in 0..65535");
  Endpoint e;
  if (!host.empty()) e.host = std::string(host);
  e.port = static_cast<std::uint16_t>(port);
  return e;
}

core::Status write_port_file(const std::string& path, std::uint16_t port) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream f(tmp, std::ios::trunc);
    if (!f) return {Errc::unavailable, fmt::format("cannot write port file {}", tmp)};
    f << port << "\n";
    if (!f.flush()) return {Errc::unavailable, fmt::format("cannot write port file {}", tmp)};
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0)
    return {Errc::unavailable, fmt::format("cannot rename {} to {}", tmp, path)};
  return {};
}

}  // namespace semservo::net
