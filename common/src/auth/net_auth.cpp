#include "semservo/auth/net_auth.hpp"

#include <fmt/format.h>
#include <spdlog/spdlog.h>

#include "semservo/auth/permissions.hpp"
#include "semservo/net/convert.hpp"

namespace semservo::auth {

namespace {
Bytes to_bytes(const std::string& s) { return Bytes(s.begin(), s.end()); }
std::string to_string(const Bytes& b) { return std::string(b.begin(), b.end()); }
}  // namespace

KeyFileAuthenticator::KeyFileAuthenticator(std::vector<Key> keys, RateLimitOptions limits,
                                           std::string server_name)
    : auth_(std::move(keys), limits), server_name_(std::move(server_name)) {}

std::string KeyFileAuthenticator::make_challenge() { return to_string(auth_.make_challenge()); }

core::Result<int> KeyFileAuthenticator::verify(const std::string& peer_address,
                                               const std::string& challenge,
                                               const v1::AuthRequest& req) {
  auto r = auth_.verify(peer_address, to_bytes(challenge), req.key_id(),
                        to_bytes(req.client_nonce()), to_bytes(req.hmac()));
  if (!r) {
    spdlog::warn("{}: refused authentication from {} for key id '{}': {}", server_name_,
                 peer_address, req.key_id(), r.error().message());
    return r.error();
  }
  spdlog::info("{}: key '{}' from {} authenticated as {}", server_name_, req.key_id(), peer_address,
               role_name(*r));
  return static_cast<int>(to_proto(*r));
}

core::Result<std::shared_ptr<net::Authenticator>> make_server_authenticator(
    const std::string& key_file, RateLimitOptions limits, const std::string& server_name) {
  auto keys = load_key_file(key_file);
  if (!keys) return keys.error();
  return std::shared_ptr<net::Authenticator>(
      std::make_shared<KeyFileAuthenticator>(std::move(*keys), limits, server_name));
}

std::function<core::Result<v1::AuthRequest>(const std::string&)> make_client_authenticate(
    Credentials creds) {
  return [creds = std::move(creds)](const std::string& challenge) -> core::Result<v1::AuthRequest> {
    if (creds.empty()) {
      return core::Error(core::Errc::unauthenticated,
                         "the server requires authentication and no key was given");
    }
    Bytes nonce = random_bytes(kNonceBytes);
    Bytes proof = compute_proof(creds.secret, to_bytes(challenge), nonce, creds.key_id);
    v1::AuthRequest req;
    req.set_key_id(creds.key_id);
    req.set_client_nonce(to_string(nonce));
    req.set_hmac(to_string(proof));
    return req;
  };
}

RateLimitOptions rate_limits(const config::Config::Auth& cfg) {
  RateLimitOptions limits;
  limits.max_failures = static_cast<int>(cfg.max_failures);
  limits.lockout = std::chrono::milliseconds(static_cast<long long>(cfg.lockout_s * 1000));
  return limits;
}

core::Result<DaemonAuth> load_daemon_auth(const config::Config::Auth& cfg,
                                          const std::string& server_name) {
  DaemonAuth out;
  if (!cfg.credentials.empty()) {
    auto a = make_server_authenticator(cfg.credentials, rate_limits(cfg), server_name);
    if (!a) return a.error();
    out.server = std::move(*a);
  }
  if (!cfg.key_file.empty()) {
    auto creds = load_credentials(cfg.key_file, cfg.key_id);
    if (!creds) return creds.error();
    out.upstream = make_client_authenticate(std::move(*creds));
  }
  return out;
}

core::Result<DaemonAuth> load_daemon_auth(const std::string& config_file,
                                          const std::string& server_name) {
  auto cfg = config::load_config_or_defaults(config_file);
  if (!cfg) return cfg.error();
  return load_daemon_auth(cfg->auth, server_name);
}

core::Result<DaemonTls> load_daemon_tls(const std::string& config_file, const TlsFlags& flags) {
  auto cfg = config::load_config_or_defaults(config_file);
  if (!cfg) return cfg.error();
  auto& t = cfg->tls;
  for (auto [flag, value] : {std::pair{&flags.cert_file, &t.cert_file},
                             {&flags.key_file, &t.key_file},
                             {&flags.ca_file, &t.ca_file},
                             {&flags.server_name, &t.server_name}})
    if (!flag->empty()) *value = *flag;
  return load_daemon_tls(t);
}

core::Result<DaemonTls> load_daemon_tls(const config::Config::Tls& f) {
  DaemonTls out;
  if (!f.cert_file.empty() || !f.key_file.empty()) {
    if (f.cert_file.empty() || f.key_file.empty())
      return core::Error(
          core::Errc::invalid_argument,
          "TLS needs both a certificate file and its private key file (--tls-cert and --tls-key, "
          "or [tls] cert_file and key_file)");
    if (auto st = check_private_file(f.key_file))
      return core::Error(st.code, "TLS " + st.message());
    auto ctx = net::make_server_tls_context(f.cert_file, f.key_file);
    if (!ctx) return ctx.error();
    out.server = std::move(*ctx);
  }
  if (!f.ca_file.empty()) {
    auto ctx = load_client_tls(f.ca_file);
    if (!ctx) return ctx.error();
    out.upstream = std::move(*ctx);
    out.upstream_name = f.server_name;
  }
  return out;
}

core::Result<net::TlsContextPtr> load_client_tls(const std::string& ca_file) {
  if (ca_file.empty()) return net::TlsContextPtr{};
  return net::make_client_tls_context(ca_file);
}

bool refuse_unauthorized(const net::SessionPtr& s, const net::Envelope& env) {
  auto st = authorize(from_proto(static_cast<v1::Role>(s->role)), env);
  if (!st) return false;
  spdlog::warn("client {}: {}", s->peer(), st.message());
  s->send(net::make_status(st, env.request_id()));
  return true;
}

}  // namespace semservo::auth
