#include "semservo/auth/auth.hpp"

#include <sys/stat.h>

#include <fcntl.h>
#include <unistd.h>
#include <algorithm>
#include <cerrno>
#include <cstring>

#include <fmt/format.h>
#include <openssl/crypto.h>
#include <openssl/evp.h>
#include <openssl/hmac.h>
#include <openssl/rand.h>
#include <toml++/toml.h>

namespace semservo::auth {

using core::Errc;
using core::Error;

std::string_view role_name(Role role) {
  switch (role) {
    case Role::viewer:
      return "viewer";
    case Role::operator_:
      return "operator";
    case Role::admin:
      return "admin";
    case Role::none:
      break;
  }
  return "none";
}

std::optional<Role> parse_role(std::string_view name) {
  if (name == "viewer") return Role::viewer;
  if (name == "operator") return Role::operator_;
  if (name == "admin") return Role::admin;
  return std::nullopt;
}

core::Status check_private_file(const std::string& path) {
  struct stat st {};
  if (::stat(path.c_str(), &st) != 0) {
    return Error(Errc::not_found, fmt::format("key file {}: {}", path, std::strerror(errno)));
  }
  if (!S_ISREG(st.st_mode)) {
    return Error(Errc::invalid_argument, fmt::format("key file {}: not a regular file", path));
  }
  if ((st.st_mode & 077) != 0) {
    return Error(Errc::permission_denied,
                 fmt::format("key file {} is accessible by group or others (mode {:04o}); "
                             "refusing to use it: run `chmod 600 {}`",
                             path, st.st_mode & 07777, path));
  }
  return {};
}

std::string to_hex(const Bytes& b) {
  static constexpr char kDigits[] = "0123456789abcdef";
  std::string s;
  s.reserve(b.size() * 2);
  for (auto c : b) {
    s.push_back(kDigits[c >> 4]);
    s.push_back(kDigits[c & 15]);
  }
  return s;
}

std::optional<Bytes> from_hex(std::string_view hex) {
  if (hex.size() % 2 != 0) return std::nullopt;
  auto nibble = [](char c) -> int {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
  };
  Bytes out(hex.size() / 2);
  for (std::size_t i = 0; i < out.size(); ++i) {
    int hi = nibble(hex[2 * i]), lo = nibble(hex[2 * i + 1]);
    if (hi < 0 || lo < 0) return std::nullopt;
    out[i] = static_cast<std::uint8_t>(hi << 4 | lo);
  }
  return out;
}

core::Result<std::vector<Key>> load_key_file(const std::string& path) {
  if (auto st = check_private_file(path)) return st;
  toml::table doc;
  try {
    doc = toml::parse_file(path);
  } catch (const toml::parse_error& e) {
    return Error(Errc::invalid_argument, fmt::format("key file {}: {} (line {})", path,
                                                     e.description(), e.source().begin.line));
  }
  const toml::array* entries = doc["key"].as_array();
  if (entries == nullptr || entries->empty()) {
    return Error(
        Errc::invalid_argument,
        fmt::format("key file {}: no [[key]] entries (each needs id, role, secret)", path));
  }
  std::vector<Key> keys;
  for (std::size_t i = 0; i < entries->size(); ++i) {
    const toml::table* t = (*entries)[i].as_table();
    if (t == nullptr) {
      return Error(Errc::invalid_argument,
                   fmt::format("key file {}: key #{} is not a table", path, i + 1));
    }
    Key k;
    k.id = (*t)["id"].value_or(std::string{});
    std::string role = (*t)["role"].value_or(std::string{});
    std::string secret = (*t)["secret"].value_or(std::string{});
    if (k.id.empty()) {
      return Error(Errc::invalid_argument,
                   fmt::format("key file {}: key #{} has no id", path, i + 1));
    }
    auto r = parse_role(role);
    if (!r) {
      return Error(
          Errc::invalid_argument,
          fmt::format("key file {}: key '{}' has role '{}' (expected viewer, operator or admin)",
                      path, k.id, role));
    }
    k.role = *r;
    auto bytes = from_hex(secret);
    if (!bytes || bytes->size() < kMinSecretBytes) {
      return Error(Errc::invalid_argument,
                   fmt::format("key file {}: key '{}' secret must be at least {} bytes of hex",
                               path, k.id, kMinSecretBytes));
    }
    k.secret = std::move(*bytes);
    if (std::any_of(keys.begin(), keys.end(), [&](const Key& o) { return o.id == k.id; })) {
      return Error(Errc::invalid_argument,
                   fmt::format("key file {}: duplicate key id '{}'", path, k.id));
    }
    keys.push_back(std::move(k));
  }
  return keys;
}

Bytes random_bytes(std::size_t n) {
  Bytes b(n);
  if (n > 0 && RAND_bytes(b.data(), static_cast<int>(n)) != 1) {
    throw std::runtime_error("RAND_bytes failed: no entropy available");
  }
  return b;
}

core::Result<Key> generate_key_file(const std::string& path, const std::string& id, Role role,
                                    std::size_t secret_bytes) {
  if (id.empty() || id.find_first_of("\"\\\n") != std::string::npos) {
    return Error(Errc::invalid_argument,
                 "key id must be non-empty and contain no quotes or newlines");
  }
  if (role == Role::none)
    return Error(Errc::invalid_argument, "key role must be viewer, operator or admin");
  if (secret_bytes < kMinSecretBytes) {
    return Error(Errc::invalid_argument,
                 fmt::format("secret must be at least {} bytes", kMinSecretBytes));
  }
  Key k{id, role, random_bytes(secret_bytes)};
  int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_EXCL, 0600);
  if (fd < 0) {
    return Error(Errc::failed_precondition,
                 fmt::format("cannot create key file {}: {}", path, std::strerror(errno)));
  }
  std::string text = fmt::format(
      "# semservo pre-shared key; keep this file mode 0600\n[[key]]\nid = \"{}\"\nrole = "
      "\"{}\"\nsecret = \"{}\"\n",
      k.id, role_name(role), to_hex(k.secret));
  bool ok = ::write(fd, text.data(), text.size()) == static_cast<ssize_t>(text.size());
  ::close(fd);
  if (!ok) return Error(Errc::internal, fmt::format("cannot write key file {}", path));
  return k;
}

Bytes compute_proof(const Bytes& secret, const Bytes& server_nonce, const Bytes& client_nonce,
                    std::string_view key_id) {
  Bytes msg;
  msg.reserve(server_nonce.size() + client_nonce.size() + key_id.size());
  msg.insert(msg.end(), server_nonce.begin(), server_nonce.end());
  msg.insert(msg.end(), client_nonce.begin(), client_nonce.end());
  msg.insert(msg.end(), key_id.begin(), key_id.end());
  Bytes out(EVP_MAX_MD_SIZE);
  unsigned int len = 0;
  if (HMAC(EVP_sha256(), secret.data(), static_cast<int>(secret.size()), msg.data(), msg.size(),
           out.data(), &len) == nullptr) {
    throw std::runtime_error("HMAC-SHA256 failed");
  }
  out.resize(len);
  return out;
}

bool constant_time_equal(const Bytes& a, const Bytes& b) {
  if (a.size() != b.size() || a.empty()) return false;
  return CRYPTO_memcmp(a.data(), b.data(), a.size()) == 0;
}

RateLimiter::RateLimiter(Options options, const core::Clock* clock)
    : options_(options), clock_(clock) {}

std::int64_t RateLimiter::now_ns() const {
  return clock_ != nullptr ? clock_->now_ns() : system_clock_.now_ns();
}

std::chrono::milliseconds RateLimiter::locked_for(const std::string& peer) const {
  std::lock_guard lock(m_);
  auto it = entries_.find(peer);
  if (it == entries_.end()) return std::chrono::milliseconds{0};
  std::int64_t left = it->second.locked_until_ns - now_ns();
  return std::chrono::milliseconds{left > 0 ? (left + 999'999) / 1'000'000 : 0};
}

void RateLimiter::record_failure(const std::string& peer) {
  std::lock_guard lock(m_);
  Entry& e = entries_[peer];
  const std::int64_t now = now_ns();
  const std::int64_t window_ns = std::chrono::nanoseconds(options_.window).count();
  std::erase_if(e.failures_ns, [&](std::int64_t t) { return now - t > window_ns; });
  e.failures_ns.push_back(now);
  if (static_cast<int>(e.failures_ns.size()) >= options_.max_failures) {
    auto lockout = options_.lockout * (1LL << std::min(e.lockouts, 20));
    lockout = std::min<std::chrono::milliseconds>(lockout, options_.max_lockout);
    e.locked_until_ns = now + std::chrono::nanoseconds(lockout).count();
    e.lockouts++;
    e.failures_ns.clear();
  }
  // Bound memory: forget peers that have been quiet for a long time.
  if (entries_.size() > 4096) {
    std::erase_if(entries_, [&](const auto& kv) {
      const auto& f = kv.second.failures_ns;
      return kv.second.locked_until_ns < now && (f.empty() || now - f.back() > window_ns);
    });
  }
}

void RateLimiter::record_success(const std::string& peer) {
  std::lock_guard lock(m_);
  entries_.erase(peer);
}

Authenticator::Authenticator(std::vector<Key> keys, RateLimiter::Options limits,
                             const core::Clock* clock)
    : limiter_(limits, clock) {
  for (auto& k : keys) {
    std::string id = k.id;
    keys_.emplace(std::move(id), std::move(k));
  }
}

core::Result<Role> Authenticator::verify(const std::string& peer, const Bytes& challenge,
                                         std::string_view key_id, const Bytes& client_nonce,
                                         const Bytes& proof) {
  // Failures count per (source address, key id): forged proofs from one address lock out that
  // address' attempts at that key, never the key's holder elsewhere.
  const std::string who = fmt::format("key id '{}' from {}", key_id, peer);
  if (auto left = limiter_.locked_for(who); left.count() > 0) {
    return Error(Errc::busy,
                 fmt::format("too many failed authentication attempts for {}; retry in {} s", who,
                             (left.count() + 999) / 1000));
  }
  auto it = keys_.find(key_id);
  // Compute a proof even for unknown ids so the time taken does not reveal which ids exist.
  static const Bytes kDummy(32, 0x5a);
  const Bytes& secret = it != keys_.end() ? it->second.secret : kDummy;
  Bytes expected = compute_proof(secret, challenge, client_nonce, key_id);
  bool ok = it != keys_.end() && client_nonce.size() >= 16 && !challenge.empty() &&
            constant_time_equal(expected, proof);
  if (!ok) {
    limiter_.record_failure(who);
    return Error(
        Errc::unauthenticated,
        fmt::format("authentication failed for key id '{}': unknown key or wrong secret", key_id));
  }
  limiter_.record_success(who);
  return it->second.role;
}

core::Result<Credentials> load_credentials(const std::string& path, const std::string& key_id) {
  auto keys = load_key_file(path);
  if (!keys) return keys.error();
  for (const auto& k : *keys) {
    if (key_id.empty() || k.id == key_id) return Credentials{k.id, k.secret};
  }
  return Error(Errc::not_found, fmt::format("key file {}: no key with id '{}'", path, key_id));
}

}  // namespace semservo::auth
