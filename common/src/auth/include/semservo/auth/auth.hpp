#pragma once
/// Authentication for every semservo link: pre-shared keys read from files only their owner can
/// read, an HMAC-SHA256 challenge-response (the key never crosses the wire), roles, and a rate
/// limiter for repeated failures.
#include <chrono>
#include <cstdint>
#include <map>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "semservo/core/clock.hpp"
#include "semservo/core/error.hpp"

namespace semservo::auth {

using Bytes = std::vector<std::uint8_t>;

/// What a client may do. Ordered: a higher role may do everything a lower one may.
enum class Role { none = 0, viewer = 1, operator_ = 2, admin = 3 };

std::string_view role_name(Role role);
/// "viewer", "operator" or "admin"; nullopt otherwise.
std::optional<Role> parse_role(std::string_view name);

/// One pre-shared key.
struct Key {
  std::string id;
  Role role = Role::none;
  Bytes secret;  ///< at least kMinSecretBytes
};

inline constexpr std::size_t kMinSecretBytes = 16;
inline constexpr std::size_t kNonceBytes = 32;

/// Refuses a file that group or others may read or write (the error says how to fix it).
core::Status check_private_file(const std::string& path);

/// Loads a key file (TOML, one or more [[key]] tables with id, role and secret as hex).
/// The file must not be group/world readable; every entry is validated.
core::Result<std::vector<Key>> load_key_file(const std::string& path);

/// Writes a new key file with mode 0600 holding one random key. Refuses to overwrite.
core::Result<Key> generate_key_file(const std::string& path, const std::string& id, Role role,
                                    std::size_t secret_bytes = 32);

/// Cryptographically random bytes (OpenSSL RAND_bytes).
Bytes random_bytes(std::size_t n);

/// HMAC-SHA256(secret, server_nonce || client_nonce || key_id), the proof a client sends.
Bytes compute_proof(const Bytes& secret, const Bytes& server_nonce, const Bytes& client_nonce,
                    std::string_view key_id);

/// Compares in time independent of where the inputs differ (CRYPTO_memcmp).
bool constant_time_equal(const Bytes& a, const Bytes& b);

std::string to_hex(const Bytes& b);
/// nullopt when `hex` has odd length or a non-hex character.
std::optional<Bytes> from_hex(std::string_view hex);

struct RateLimitOptions {
  int max_failures = 5;
  std::chrono::milliseconds window{60'000};
  std::chrono::milliseconds lockout{10'000};
  std::chrono::milliseconds max_lockout{300'000};
};

/// Limits repeated failures per peer: after `max_failures` within `window`, the peer is locked
/// out for `lockout` (doubling on each further lockout, up to `max_lockout`).
/// Thread safety: all members are safe to call concurrently.
class RateLimiter {
 public:
  using Options = RateLimitOptions;
  explicit RateLimiter(Options options = {}, const core::Clock* clock = nullptr);

  /// Remaining lockout for `peer`, zero when it may try.
  std::chrono::milliseconds locked_for(const std::string& peer) const;
  void record_failure(const std::string& peer);
  void record_success(const std::string& peer);

 private:
  struct Entry {
    std::vector<std::int64_t> failures_ns;
    std::int64_t locked_until_ns = 0;
    int lockouts = 0;
  };
  std::int64_t now_ns() const;

  Options options_;
  const core::Clock* clock_;
  core::SystemClock system_clock_;
  mutable std::mutex m_;
  std::map<std::string, Entry> entries_;
};

/// Server side of the handshake. Thread safety: safe to share between sessions.
class Authenticator {
 public:
  explicit Authenticator(std::vector<Key> keys, RateLimitOptions limits = {},
                         const core::Clock* clock = nullptr);

  /// A fresh server nonce for Hello.auth_challenge.
  Bytes make_challenge() const { return random_bytes(kNonceBytes); }

  /// Checks a client's proof against the challenge it was sent; `peer` is its source address.
  /// Failures are rate-limited per (peer, key id). Errors: unauthenticated (unknown key id or
  /// wrong proof: the reason does not say which), busy (too many failures; retry later).
  core::Result<Role> verify(const std::string& peer, const Bytes& challenge,
                            std::string_view key_id, const Bytes& client_nonce, const Bytes& proof);

  std::size_t key_count() const { return keys_.size(); }

 private:
  std::map<std::string, Key, std::less<>> keys_;
  RateLimiter limiter_;
};

/// Client credentials: the key it proves it holds.
struct Credentials {
  std::string key_id;
  Bytes secret;
  bool empty() const { return key_id.empty(); }
};

/// Loads credentials from a key file; `key_id` empty picks the file's only (or first) key.
core::Result<Credentials> load_credentials(const std::string& path, const std::string& key_id = {});

}  // namespace semservo::auth
