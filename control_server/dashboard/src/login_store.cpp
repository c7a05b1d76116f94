#include "semservo/dashboard/login_store.hpp"

#include <algorithm>

#include <fmt/format.h>
#include <spdlog/spdlog.h>

namespace semservo::dashboard {

using json = nlohmann::json;

namespace {
constexpr std::size_t kMaxSessions = 256;
constexpr std::size_t kMaxChallenges = 1024;
}  // namespace

LoginStore::LoginStore(const DashboardOptions& o)
    : session_ttl_(o.session_ttl), challenge_ttl_(o.challenge_ttl) {
  if (!o.keys.empty()) authn_ = std::make_unique<auth::Authenticator>(o.keys, o.limits);
}

Who LoginStore::identify(std::string_view cookie_header) {
  Who w;
  if (!authn_) {
    w.ok = true;
    w.role = auth::Role::admin;
    return w;
  }
  auto tok = cookie_value(cookie_header, kCookie);
  if (tok.empty()) return w;
  std::lock_guard l(m_);
  auto it = sessions_.find(tok);
  if (it == sessions_.end()) return w;
  if (it->second.expires < Clock::now()) {
    sessions_.erase(it);
    return w;
  }
  w.ok = true;
  w.key_id = it->second.key_id;
  w.role = it->second.role;
  w.token = tok;
  return w;
}

bool LoginStore::token_valid(const std::string& tok) {
  if (!authn_) return true;
  std::lock_guard l(m_);
  auto it = sessions_.find(tok);
  return it != sessions_.end() && it->second.expires >= Clock::now();
}

std::string LoginStore::who_text(const Who& w) const {
  return authn_ ? fmt::format("key '{}' ({})", w.key_id, auth::role_name(w.role))
                : std::string("(no login)");
}

Reply LoginStore::challenge() {
  if (!authn_) return json_reply(http::status::ok, {{"auth_required", false}});
  auto nonce = authn_->make_challenge();
  auto hex = auth::to_hex(nonce);
  std::lock_guard l(m_);
  const auto now = Clock::now();
  std::erase_if(challenges_, [&](const auto& kv) { return kv.second.expires < now; });
  if (challenges_.size() >= kMaxChallenges) challenges_.erase(challenges_.begin());
  challenges_[hex] = {std::move(nonce), now + challenge_ttl_};
  return json_reply(http::status::ok, {{"auth_required", true}, {"nonce", hex}});
}

std::optional<auth::Bytes> LoginStore::take_challenge(const std::string& nonce_hex) {
  std::lock_guard l(m_);
  auto it = challenges_.find(nonce_hex);
  if (it == challenges_.end()) return std::nullopt;
  std::optional<auth::Bytes> nonce;
  if (it->second.expires >= Clock::now()) nonce = std::move(it->second.nonce);
  challenges_.erase(it);
  return nonce;
}

std::string LoginStore::open_session(const std::string& key_id, auth::Role role) {
  const auto token = auth::to_hex(auth::random_bytes(32));
  std::lock_guard l(m_);
  const auto now = Clock::now();
  std::erase_if(sessions_, [&](const auto& kv) { return kv.second.expires < now; });
  if (sessions_.size() >= kMaxSessions) {
    auto oldest = std::min_element(
        sessions_.begin(), sessions_.end(),
        [](const auto& a, const auto& b) { return a.second.expires < b.second.expires; });
    sessions_.erase(oldest);
  }
  sessions_[token] = {key_id, role, now + session_ttl_};
  return token;
}

Reply LoginStore::login(const std::string& body, const std::string& peer) {
  if (!authn_) return json_reply(http::status::ok, {{"auth_required", false}, {"role", "admin"}});
  json b;
  try {
    b = json::parse(body);
  } catch (const json::exception&) {
    return error_reply(http::status::bad_request,
                       "login body must be JSON {key_id, nonce, client_nonce, proof}");
  }
  auto field = [&](const char* k) {
    return b.is_object() && b.contains(k) && b[k].is_string() ? b[k].get<std::string>()
                                                              : std::string();
  };
  const auto key_id = field("key_id"), nonce_hex = field("nonce");
  auto client_nonce = auth::from_hex(field("client_nonce"));
  auto proof = auth::from_hex(field("proof"));
  if (key_id.empty() || nonce_hex.empty() || !client_nonce || !proof || client_nonce->size() < 16) {
    return error_reply(http::status::bad_request,
                       "login needs key_id, nonce, client_nonce (>= 16 bytes hex) and proof (hex)");
  }
  auto nonce = take_challenge(nonce_hex);
  if (!nonce) {
    return error_reply(http::status::unauthorized,
                       "the login challenge expired or was already used; try again");
  }
  auto role = authn_->verify(peer, *nonce, key_id, *client_nonce, *proof);
  if (!role) {
    spdlog::warn("dashboard: refused login for key id '{}' from {}: {}", key_id, peer,
                 role.error().message());
    return error_reply(role.error().code == core::Errc::busy ? http::status::too_many_requests
                                                             : http::status::unauthorized,
                       role.error().message());
  }
  const auto token = open_session(key_id, *role);
  spdlog::info("dashboard: key '{}' logged in from {} as {}", key_id, peer, auth::role_name(*role));
  auto r = json_reply(http::status::ok,
                      {{"key_id", key_id}, {"role", std::string(auth::role_name(*role))}});
  r.headers.emplace_back(
      "Set-Cookie", fmt::format("{}={}; Path=/; HttpOnly; SameSite=Strict; Max-Age={}", kCookie,
                                token, session_ttl_.count()));
  return r;
}

Reply LoginStore::logout(std::string_view cookie_header) {
  auto tok = cookie_value(cookie_header, kCookie);
  if (!tok.empty()) {
    std::lock_guard l(m_);
    sessions_.erase(tok);
  }
  auto r = json_reply(http::status::ok, {{"logged_out", true}});
  r.headers.emplace_back("Set-Cookie",
                         fmt::format("{}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0", kCookie));
  return r;
}

}  // namespace semservo::dashboard
