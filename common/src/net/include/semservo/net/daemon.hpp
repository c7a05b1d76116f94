#pragma once
/// What both daemons (image server, control server) do the same way around their net::Server:
/// its options from theirs, listening with the port file, and waiting out the sessions at stop.
#include <chrono>
#include <cstdint>
#include <string>
#include <thread>

#include "semservo/net/endpoint.hpp"
#include "semservo/net/server.hpp"

namespace semservo::net {

/// The server options of a daemon whose options carry listen, session, authenticator,
/// insecure_no_auth and tls (ImageServerOptions, ControlServerOptions).
template <class DaemonOptions>
ServerOptions daemon_server_options(const DaemonOptions& o, std::string software,
                                    std::string peer_kind) {
  ServerOptions so;
  so.listen = o.listen;
  so.session = o.session;
  so.software = std::move(software);
  so.peer_kind = std::move(peer_kind);
  so.authenticator = o.authenticator;
  so.insecure_no_auth = o.insecure_no_auth;
  so.tls = o.tls;
  return so;
}

/// Listens and, when `port_file` is set, writes the bound port there; returns the port.
inline core::Result<std::uint16_t> listen_and_write_port(Server& server,
                                                         const std::string& port_file) {
  auto port = server.listen();
  if (!port) return port.error();
  if (!port_file.empty()) {
    if (auto st = write_port_file(port_file, *port)) return st;
  }
  return port;
}

/// After Server::stop(deadline): waits until every session has closed, at most the deadline and
/// 200 ms, so the network thread can be stopped without cutting a flush short.
inline void wait_sessions_closed(const Server& server, std::chrono::milliseconds deadline) {
  const auto until = std::chrono::steady_clock::now() + deadline + std::chrono::milliseconds(200);
  while (server.session_count() > 0 && std::chrono::steady_clock::now() < until)
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
}

}  // namespace semservo::net
