#include "semservo/config/daemon_config.hpp"

namespace semservo::config {

core::Result<net::Endpoint> endpoint_of(const config::Config& c, std::string_view table,
                                        std::string_view key, const std::string& text) {
  auto ep = net::parse_endpoint(text);
  if (!ep) return core::Error(ep.error().code, c.where(table, key) + ": " + ep.error().message());
  return ep;
}

void apply_session(const config::Config::Daemon& d, net::SessionOptions& s) {
  s.frame_queue_depth = static_cast<std::size_t>(d.queue_depth);
  s.max_message_bytes = static_cast<std::size_t>(d.max_message_mib) << 20;
  s.heartbeat_interval = std::chrono::milliseconds(d.heartbeat_ms);
  s.idle_timeout = std::chrono::milliseconds(d.idle_timeout_ms);
}

}  // namespace semservo::config
