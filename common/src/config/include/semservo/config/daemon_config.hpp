#pragma once
/// The parts of the configuration both daemons apply the same way: endpoints and sessions.
#include <string>
#include <string_view>

#include "semservo/config/config.hpp"
#include "semservo/net/endpoint.hpp"
#include "semservo/net/session.hpp"

namespace semservo::config {

/// `text`, the value of table.key in `c`, as an endpoint; an error names the file or the flag.
core::Result<net::Endpoint> endpoint_of(const config::Config& c, std::string_view table,
                                        std::string_view key, const std::string& text);

/// The session settings of a daemon's table (queue depth, message limit, heartbeat, idle).
void apply_session(const config::Config::Daemon& d, net::SessionOptions& s);

}  // namespace semservo::config
