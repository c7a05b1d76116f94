// What every command group of the CLI shares: credentials, connecting, exit codes, errors, JSON.
#include "cli.hpp"

#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include <google/protobuf/util/json_util.h>
#include <nlohmann/json.hpp>

#include "semservo/auth/net_auth.hpp"

namespace semservo::cli {

void apply_client_flags(Context& ctx) {
  auto& c = ctx.config.client;
  const auto set = [&](const char* key, std::string& field, const std::string& value,
                       const char* origin) {
    field = value;
    ctx.config.origin[std::string("client.") + key] = origin;
  };
  // --key, else $SEMSERVO_KEY_FILE, else the config; a key file named outside the config comes
  // without the config's key id.
  const char* env_key = std::getenv("SEMSERVO_KEY_FILE");
  if (!ctx.key_file.empty() || (env_key != nullptr && *env_key != 0)) {
    const char* origin = ctx.key_file.empty() ? "$SEMSERVO_KEY_FILE" : "--key";
    set("key_file", c.key_file, ctx.key_file.empty() ? env_key : ctx.key_file, origin);
    set("key_id", c.key_id, ctx.key_id, ctx.key_id.empty() ? origin : "--key-id");
  } else if (!ctx.key_id.empty()) {
    set("key_id", c.key_id, ctx.key_id, "--key-id");
  }
  const char* env_ca = std::getenv("SEMSERVO_TLS_CA");
  if (!ctx.tls_ca_file.empty()) {
    set("tls_ca_file", c.tls_ca_file, ctx.tls_ca_file, "--tls-ca");
  } else if (env_ca != nullptr && *env_ca != 0) {
    set("tls_ca_file", c.tls_ca_file, env_ca, "$SEMSERVO_TLS_CA");
  }
  if (!ctx.tls_server_name.empty())
    set("tls_server_name", c.tls_server_name, ctx.tls_server_name, "--tls-server-name");
  if (!ctx.server.empty()) set("server", c.server, ctx.server, "--server");
  ctx.server = c.server;
}

client::ClientOptions client_options(const Context& ctx) {
  client::ClientOptions o;
  const auto& c = ctx.config.client;
  o.tls_server_name = c.tls_server_name;
  // TLS that cannot be set up is an error, never a quiet fall-back to plain TCP.
  auto tls = auth::load_client_tls(c.tls_ca_file);
  if (!tls) throw std::runtime_error(tls.error().message());
  o.tls = std::move(*tls);
  if (!c.key_file.empty()) {
    auto creds = auth::load_credentials(c.key_file, c.key_id);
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
