// What every command group of the CLI shares: credentials, connecting, exit codes, errors, JSON.
#include "cli.hpp"

#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include <google/protobuf/util/json_util.h>
#include <nlohmann/json.hpp>

#include "semservo/auth/config.hpp"
#include "semservo/auth/net_auth.hpp"

namespace semservo::cli {

client::ClientOptions client_options(const Context& ctx) {
  client::ClientOptions o;
  std::string key_file = ctx.key_file, key_id = ctx.key_id;
  std::string tls_ca = ctx.tls_ca_file;
  o.tls_server_name = ctx.tls_server_name;
  if (key_file.empty() && std::getenv("SEMSERVO_KEY_FILE") != nullptr)
    key_file = std::getenv("SEMSERVO_KEY_FILE");
  if (tls_ca.empty() && std::getenv("SEMSERVO_TLS_CA") != nullptr)
    tls_ca = std::getenv("SEMSERVO_TLS_CA");
  if (!ctx.config_file.empty()) {
    if (auto c = auth::load_config(ctx.config_file)) {
      if (key_file.empty()) {
        key_file = c->client.key_file;
        if (key_id.empty()) key_id = c->client.key_id;
      }
      if (tls_ca.empty()) tls_ca = c->client.tls_ca_file;
      if (o.tls_server_name.empty()) o.tls_server_name = c->client.tls_server_name;
    }
  }
  // TLS that cannot be set up is an error, never a quiet fall-back to plain TCP.
  auto tls = auth::load_client_tls(tls_ca);
  if (!tls) throw std::runtime_error(tls.error().message());
  o.tls = std::move(*tls);
  if (!key_file.empty()) {
    auto creds = auth::load_credentials(key_file, key_id);
    if (!creds) {
      // Reported when the server asks for a key, so commands against an open server still work.
      const std::string why = creds.error().message();
      o.authenticate = [why](const std::string&) -> core::Result<v1::AuthRequest> {
        return core::Error(core::Errc::unauthenticated, why);
      };
    } else {
      o.authenticate = auth::make_client_authenticate(std::move(*creds));
    }
  }
  return o;
}

core::Result<std::unique_ptr<client::Client>> open_client(const Context& ctx) {
  auto c = std::make_unique<client::Client>(client_options(ctx));
  if (auto st = c->connect(ctx.server, std::chrono::milliseconds(3000))) return st;
  return c;
}

int exit_code_for(const core::Error& e) {
  using core::Errc;
  auto is = [&](Errc c) { return e.code == core::make_error_code(c); };
  if (is(Errc::unavailable)) return kUnreachable;
  if (is(Errc::timeout)) return kTimeout;
  if (is(Errc::busy)) return kBusy;
  if (is(Errc::cancelled)) return kCancelled;
  if (is(Errc::unauthenticated) || is(Errc::permission_denied)) return kDenied;
  if (is(Errc::invalid_argument) || is(Errc::out_of_range) || is(Errc::not_found) ||
      is(Errc::failed_precondition))
    return kRejected;
  return kFailed;
}

int report_failure(const Context& ctx, const core::Error& e, int exit_code) {
  using nlohmann::json;
  if (ctx.json)
    std::printf(
        "%s\n",
        json{{"ok", false}, {"error", e.message()}, {"code", e.code.message()}}.dump().c_str());
  std::fprintf(stderr, "semservo: %s\n", e.message().c_str());
  return exit_code;
}

std::string to_json_string(const google::protobuf::Message& m, bool print_defaults) {
  std::string out;
  google::protobuf::util::JsonPrintOptions o;
  o.preserve_proto_field_names = true;
  o.always_print_primitive_fields = print_defaults;
  (void)google::protobuf::util::MessageToJsonString(m, &out, o);
  return out;
}

}  // namespace semservo::cli
