#include <sys/stat.h>

#include <filesystem>
#include <fstream>

#include <catch2/catch.hpp>

#include "semservo/auth/auth.hpp"
#include "semservo/auth/permissions.hpp"

using namespace semservo::auth;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path;
  TempDir() {
    path = fs::temp_directory_path() / fs::path("semservo-auth-" + to_hex(random_bytes(6)));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

void write_file(const fs::path& p, const std::string& text, mode_t mode) {
  std::ofstream(p) << text;
  ::chmod(p.c_str(), mode);
}

const std::string kTwoKeys =
    "[[key]]\nid = \"alice\"\nrole = \"operator\"\nsecret = \"00112233445566778899aabbccddeeff\"\n"
    "[[key]]\nid = \"bob\"\nrole = \"viewer\"\nsecret = \"ffeeddccbbaa99887766554433221100ff\"\n";

}  // namespace

TEST_CASE("a private key file loads with ids, roles and secrets", "[unit][auth]") {
  TempDir d;
  write_file(d.path / "keys.toml", kTwoKeys, 0600);
  auto keys = load_key_file((d.path / "keys.toml").string());
  REQUIRE(keys.ok());
  REQUIRE(keys->size() == 2);
  CHECK(keys->at(0).id == "alice");
  CHECK(keys->at(0).role == Role::operator_);
  CHECK(keys->at(0).secret.size() == 16);
  CHECK(keys->at(1).role == Role::viewer);
}

TEST_CASE("a key file readable by group or others is refused with a fix", "[unit][auth]") {
  TempDir d;
  for (mode_t mode : {0644, 0640, 0604, 0660}) {
    write_file(d.path / "keys.toml", kTwoKeys, mode);
    auto keys = load_key_file((d.path / "keys.toml").string());
    REQUIRE_FALSE(keys.ok());
    CHECK(keys.error().code == semservo::core::Errc::permission_denied);
    CHECK_THAT(keys.error().reason, Catch::Contains("chmod 600"));
  }
}

TEST_CASE("bad key files name what is wrong", "[unit][auth]") {
  TempDir d;
  auto load = [&](const std::string& text) {
    write_file(d.path / "k.toml", text, 0600);
    return load_key_file((d.path / "k.toml").string());
  };
  CHECK_THAT(load("").error().reason, Catch::Contains("no [[key]]"));
  CHECK_THAT(load("[[key]]\nid=\"a\"\nrole=\"king\"\nsecret=\"00112233445566778899aabbccddeeff\"\n")
                 .error()
                 .reason,
             Catch::Contains("role 'king'"));
  CHECK_THAT(load("[[key]]\nid=\"a\"\nrole=\"viewer\"\nsecret=\"0011\"\n").error().reason,
             Catch::Contains("at least 16 bytes"));
  CHECK_THAT(
      load("[[key]]\nid=\"a\"\nrole=\"viewer\"\nsecret=\"zz112233445566778899aabbccddeeff\"\n")
          .error()
          .reason,
      Catch::Contains("hex"));
  CHECK_THAT(load("[[key\n").error().reason, Catch::Contains("line"));
  CHECK(load_key_file((d.path / "missing.toml").string()).error().code ==
        semservo::core::Errc::not_found);
}

TEST_CASE("generated key files are private and round-trip", "[unit][auth]") {
  TempDir d;
  auto p = (d.path / "gen.toml").string();
  auto k = generate_key_file(p, "ops", Role::admin);
  REQUIRE(k.ok());
  struct stat st {};
  REQUIRE(::stat(p.c_str(), &st) == 0);
  CHECK((st.st_mode & 0777) == 0600);
  auto creds = load_credentials(p);
  REQUIRE(creds.ok());
  CHECK(creds->key_id == "ops");
  CHECK(creds->secret == k->secret);
  CHECK_FALSE(generate_key_file(p, "ops", Role::admin).ok());  // never overwrites
}

TEST_CASE("HMAC proof matches RFC 4231 test case 2", "[unit][auth]") {
  // RFC 4231 case 2: key "Jefe", data "what do ya want for nothing?".
  Bytes key{'J', 'e', 'f', 'e'};
  std::string data = "what do ya want for nothing?";
  Bytes server(data.begin(), data.begin() + 10), client(data.begin() + 10, data.begin() + 20);
  auto proof = compute_proof(key, server, client, data.substr(20));
  CHECK(to_hex(proof) == "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843");
}

TEST_CASE("the authenticator accepts the right proof and refuses others", "[unit][auth]") {
  Key alice{"alice", Role::operator_, Bytes(32, 7)};
  Authenticator a({alice});
  Bytes challenge = a.make_challenge();
  Bytes nonce = random_bytes(32);
  auto good = compute_proof(alice.secret, challenge, nonce, "alice");
  auto r = a.verify("peer1", challenge, "alice", nonce, good);
  REQUIRE(r.ok());
  CHECK(*r == Role::operator_);

  auto wrong = compute_proof(Bytes(32, 8), challenge, nonce, "alice");
  auto bad = a.verify("peer1", challenge, "alice", nonce, wrong);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.error().code == semservo::core::Errc::unauthenticated);
  // A proof for another challenge (a replay) is refused.
  auto replay = a.verify("peer1", a.make_challenge(), "alice", nonce, good);
  CHECK_FALSE(replay.ok());
  // Unknown key ids are refused with the same reason shape.
  auto unknown = a.verify("peer1", challenge, "mallory", nonce, good);
  CHECK(unknown.error().code == semservo::core::Errc::unauthenticated);
  // Secret bytes never appear in the reason.
  CHECK(bad.error().reason.find(to_hex(alice.secret)) == std::string::npos);
}

TEST_CASE("repeated failures lock a peer out, others are unaffected", "[unit][auth]") {
  semservo::core::VirtualClock clock(1'000'000'000);
  Key k{"k", Role::viewer, Bytes(32, 1)};
  RateLimiter::Options opt;
  opt.max_failures = 3;
  opt.lockout = std::chrono::milliseconds(5000);
  Authenticator a({k}, opt, &clock);
  Bytes ch = a.make_challenge(), nonce = random_bytes(32), junk(32, 0);
  for (int i = 0; i < 3; ++i) {
    CHECK(a.verify("evil", ch, "k", nonce, junk).error().code ==
          semservo::core::Errc::unauthenticated);
  }
  auto good = compute_proof(k.secret, ch, nonce, "k");
  auto locked = a.verify("evil", ch, "k", nonce, good);
  REQUIRE_FALSE(locked.ok());
  CHECK(locked.error().code == semservo::core::Errc::busy);
  CHECK_THAT(locked.error().reason, Catch::Contains("retry in 5 s"));
  CHECK(a.verify("friend", ch, "k", nonce, good).ok());
  clock.advance_ns(5'001'000'000);
  CHECK(a.verify("evil", ch, "k", nonce, good).ok());
}

TEST_CASE("lockouts double on repeated abuse up to a cap", "[unit][auth]") {
  semservo::core::VirtualClock clock(0);
  RateLimiter::Options opt;
  opt.max_failures = 1;
  opt.lockout = std::chrono::milliseconds(1000);
  opt.max_lockout = std::chrono::milliseconds(3000);
  RateLimiter rl(opt, &clock);
  rl.record_failure("p");
  CHECK(rl.locked_for("p").count() == 1000);
  clock.advance_ns(1'000'000'000);
  rl.record_failure("p");
  CHECK(rl.locked_for("p").count() == 2000);
  clock.advance_ns(2'000'000'000);
  rl.record_failure("p");
  CHECK(rl.locked_for("p").count() == 3000);
}

TEST_CASE("constant-time compare", "[unit][auth]") {
  CHECK(constant_time_equal(Bytes{1, 2, 3}, Bytes{1, 2, 3}));
  CHECK_FALSE(constant_time_equal(Bytes{1, 2, 3}, Bytes{1, 2, 4}));
  CHECK_FALSE(constant_time_equal(Bytes{1, 2, 3}, Bytes{1, 2}));
  CHECK_FALSE(constant_time_equal(Bytes{}, Bytes{}));
}

TEST_CASE("roles gate each request kind", "[unit][auth]") {
  semservo::v1::Envelope move;
  move.mutable_device_command()->set_device("stage");
  move.mutable_device_command()->set_action("move");
  semservo::v1::Envelope read;
  read.mutable_device_command()->set_device("stage");
  read.mutable_device_command()->set_action("read");
  semservo::v1::Envelope task;
  task.mutable_task_request()->set_task("autofocus");
  semservo::v1::Envelope grab;
  grab.mutable_grab();
  semservo::v1::Envelope hello;
  hello.mutable_hello();

  auto denied = authorize(Role::viewer, move);
  REQUIRE(denied);
  CHECK(denied.code == semservo::core::Errc::permission_denied);
  CHECK_THAT(denied.reason, Catch::Contains("device_command stage move") &&
                                Catch::Contains("role viewer") &&
                                Catch::Contains("needs operator"));
  CHECK_FALSE(authorize(Role::viewer, read));
  CHECK_FALSE(authorize(Role::viewer, grab));
  CHECK(authorize(Role::viewer, task));
  CHECK_FALSE(authorize(Role::operator_, task));
  CHECK_FALSE(authorize(Role::operator_, move));
  CHECK_FALSE(authorize(Role::admin, move));
  CHECK(authorize(Role::none, grab).code == semservo::core::Errc::unauthenticated);
  CHECK_FALSE(authorize(Role::none, hello));
  CHECK(from_proto(to_proto(Role::operator_)) == Role::operator_);
}
