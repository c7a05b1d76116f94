#pragma once
/// HOST:PORT endpoints as given on command lines and in config files.
#include <cstdint>
#include <string>
#include <string_view>

#include "semservo/core/error.hpp"

namespace semservo::net {

struct Endpoint {
  std::string host = "127.0.0.1";
  std::uint16_t port = 0;  ///< 0: ephemeral (listen side)
  std::string str() const { return host + ":" + std::to_string(port); }
};

/// Parses "HOST:PORT", "[v6]:PORT" or ":PORT" (host 127.0.0.1); invalid_argument naming the text.
core::Result<Endpoint> parse_endpoint(std::string_view text);

/// Writes `port` and a newline to `path` atomically (write then rename), for tests and scripts
/// that start a daemon on port 0.
core::Status write_port_file(const std::string& path, std::uint16_t port);

}  // namespace semservo::net
