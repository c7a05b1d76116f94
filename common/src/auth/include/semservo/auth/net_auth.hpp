#pragma once
/// Plugs the key-file authentication into the network layer: the server side as a
/// net::Authenticator, the client side as ConnectOptions::authenticate.
#include <functional>
#include <memory>
#include <string>

#include "semservo/auth/auth.hpp"
#include "semservo/config/config.hpp"
#include "semservo/net/connection.hpp"
#include "semservo/net/server.hpp"

namespace semservo::auth {

/// Verifies AuthRequests against a key file's keys; logs every refusal. Failures are
/// rate-limited per (source address, key id).
/// Thread safety: safe to share between sessions.
class KeyFileAuthenticator final : public net::Authenticator {
 public:
  KeyFileAuthenticator(std::vector<Key> keys, RateLimitOptions limits, std::string server_name);
  std::string make_challenge() override;
  core::Result<int> verify(const std::string& peer_address, const std::string& challenge,
                           const v1::AuthRequest& req) override;

 private:
  auth::Authenticator auth_;
  std::string server_name_;
};

/// Loads `key_file` (refusing a group/world-readable file) and builds the authenticator.
core::Result<std::shared_ptr<net::Authenticator>> make_server_authenticator(
    const std::string& key_file, RateLimitOptions limits, const std::string& server_name);

/// What a daemon needs from the [auth] table of its configuration: the authenticator for its own
/// clients (null when no credentials file is configured) and its answer to an upstream server.
struct DaemonAuth {
  std::shared_ptr<net::Authenticator> server;
  std::function<core::Result<v1::AuthRequest>(const std::string&)> upstream;
};
/// Reads [auth]; a key file readable by group or others is refused here, at start-up.
core::Result<DaemonAuth> load_daemon_auth(const config::Config::Auth& cfg,
                                          const std::string& server_name);
/// The same for the [auth] table of `config_file` (none when it is empty).
core::Result<DaemonAuth> load_daemon_auth(const std::string& config_file,
                                          const std::string& server_name);
/// The lockout of [auth] max_failures and lockout_s.
RateLimitOptions rate_limits(const config::Config::Auth& cfg);

/// What a daemon needs for TLS: a context for its listener (null: plain TCP) and one for its
/// outgoing link (null: plain TCP) with the name the upstream certificate must carry.
struct DaemonTls {
  net::TlsContextPtr server;
  net::TlsContextPtr upstream;
  std::string upstream_name;
};
/// Builds the contexts of [tls] (the file's values under the command line's --tls-* flags). A
/// private key readable by group or others is refused, as for the pre-shared key file; errors
/// name the file.
core::Result<DaemonTls> load_daemon_tls(const config::Config::Tls& cfg);
/// Overrides for [tls] of a file; an empty field keeps the file's value.
struct TlsFlags {
  std::string cert_file, key_file, ca_file, server_name;
};
/// The same for the [tls] table of `config_file` (none when it is empty) under `flags`.
core::Result<DaemonTls> load_daemon_tls(const std::string& config_file, const TlsFlags& flags);
/// The client side alone: TLS when `ca_file` is not empty.
core::Result<net::TlsContextPtr> load_client_tls(const std::string& ca_file);

/// A ConnectOptions::authenticate that proves `creds` with a fresh client nonce.
std::function<core::Result<v1::AuthRequest>(const std::string&)> make_client_authenticate(
    Credentials creds);

/// The first step of every daemon's on_message: when the session's role may not send `env`,
/// logs the refusal, answers with its Status and returns true.
bool refuse_unauthorized(const net::SessionPtr& s, const net::Envelope& env);

}  // namespace semservo::auth
