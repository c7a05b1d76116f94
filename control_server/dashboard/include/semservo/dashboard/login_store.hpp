#pragma once
/// The dashboard's logins: challenges handed out for the browser's HMAC proof, and the
/// sessions (cookie tokens) that a verified proof opens, each with the key's role.
#include <chrono>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>

#include "semservo/auth/auth.hpp"
#include "semservo/dashboard/dashboard.hpp"
#include "semservo/dashboard/http_util.hpp"

namespace semservo::dashboard {

/// Who sent a request: ok = logged in (always, without keys: then as admin).
struct Who {
  bool ok = false;
  std::string key_id;
  auth::Role role = auth::Role::none;
  std::string token;
};

/// Thread safety: every member may be called from any thread.
class LoginStore {
 public:
  using Clock = std::chrono::steady_clock;
  static constexpr const char* kCookie = "semservo_session";

  explicit LoginStore(const DashboardOptions& options);

  /// False without keys: every browser is admin and the login calls answer so.
  bool auth_required() const { return authn_ != nullptr; }
  /// The login behind a request's Cookie header.
  Who identify(std::string_view cookie_header);
  /// Still logged in (not logged out, not expired)?
  bool token_valid(const std::string& token);
  /// "key 'ops' (operator)" for logs and run owners.
  std::string who_text(const Who& w) const;

  /// POST /api/login/challenge: a fresh nonce to sign.
  Reply challenge();
  /// POST /api/login: checks the proof for a nonce of ours and opens a session (Set-Cookie).
  Reply login(const std::string& body, const std::string& peer);
  /// POST /api/logout: ends the session and clears the cookie.
  Reply logout(std::string_view cookie_header);

 private:
  struct Session {
    std::string key_id;
    auth::Role role = auth::Role::none;
    Clock::time_point expires;
  };
  struct Challenge {
    auth::Bytes nonce;
    Clock::time_point expires;
  };
  /// Takes the nonce issued as `nonce_hex` if it is still valid (each is used once).
  std::optional<auth::Bytes> take_challenge(const std::string& nonce_hex);
  std::string open_session(const std::string& key_id, auth::Role role);

  std::chrono::seconds session_ttl_, challenge_ttl_;
  std::unique_ptr<auth::Authenticator> authn_;
  std::mutex m_;
  std::map<std::string, Session> sessions_;
  std::map<std::string, Challenge> challenges_;
};

}  // namespace semservo::dashboard
