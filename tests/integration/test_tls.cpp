// TLS on every link: the image server and control server listening with TLS only, the control
// server's link to the image server over TLS, and clients through client_lib; certificates are
// made at test time. Plain TCP against a TLS port, a wrong CA, a wrong name and a key file others
// can read are refused with errors that say so.
#include <sys/stat.h>
#include <sys/wait.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>

#include <catch2/catch.hpp>

#include "rig_support.hpp"
#include "semservo/auth/net_auth.hpp"
#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/core/frame_queue.hpp"
#include "semservo/image_server/image_server.hpp"
#include "semservo/tasks/service.hpp"
#include "semservo_test/test_pki.hpp"

namespace semservo::test {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;

bool is(const core::Error& e, core::Errc c) { return e.code == core::make_error_code(c); }

/// Both daemons with TLS and keys, as they would run on two hosts.
struct TlsRig {
  fs::path dir = make_rig_dir("tls");
  TestPki pki = write_test_pki(dir);
  fs::path config = dir / "semservo.toml";
  std::unique_ptr<image_server::ImageServer> image;
  std::unique_ptr<control_server::ControlServer> control;
  std::uint16_t image_port = 0, control_port = 0;

  TlsRig() {
    write_rig_keys(dir, {{"ops", auth::Role::operator_}, {"link", auth::Role::operator_}});
    std::ofstream(config)
        << "[auth]\ncredentials = \"credentials.toml\"\nkey_file = \"link.key\"\n"
        << "[tls]\ncert_file = \"server.crt\"\nkey_file = \"server.key\"\nca_file = \"ca.crt\"\n";
    auto da = auth::load_daemon_auth(config.string(), "test");
    REQUIRE(da.ok());
    auto tls = auth::load_daemon_tls(config.string(), {});
    INFO(tls.error().message());
    REQUIRE(tls.ok());
    REQUIRE(tls->server != nullptr);
    REQUIRE(tls->upstream != nullptr);

    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.initial_params = {{"width", 64}, {"height", 64}, {"dwell_ns", 200}};
    io.shutdown_deadline = 500ms;
    io.authenticator = da->server;
    io.tls = tls->server;
    image = std::make_unique<image_server::ImageServer>(io, image_server::make_backend(io.backend));
    auto ip = image->start();
    REQUIRE(ip.ok());
    image_port = *ip;

    control_server::ControlServerOptions co;
    co.listen = {"127.0.0.1", 0};
    co.link.image_server = {"127.0.0.1", image_port};
    co.link.backoff_initial = 20ms;
    co.link.authenticate = da->upstream;
    co.link.tls = tls->upstream;
    co.authenticator = da->server;
    co.tls = tls->server;
    co.config_file = config.string();
    co.shutdown_deadline = 500ms;
    control = std::make_unique<control_server::ControlServer>(co, tasks::make_task_service);
    auto cp = control->start();
    REQUIRE(cp.ok());
    control_port = *cp;
  }

  ~TlsRig() { stop_rig(control, image, dir); }

  /// Options of a client holding `key` (empty: none) and trusting `ca` (empty: plain TCP).
  client::ClientOptions options(const std::string& key, const fs::path& ca) {
    client::ClientOptions o;
    if (!key.empty()) {
      auto creds = auth::load_credentials((dir / (key + ".key")).string());
      REQUIRE(creds.ok());
      o.authenticate = auth::make_client_authenticate(*creds);
    }
    if (!ca.empty()) {
      auto t = auth::load_client_tls(ca.string());
      INFO(t.error().message());
      REQUIRE(t.ok());
      o.tls = *t;
    }
    return o;
  }

  core::Status connect(client::Client& c) { return c.connect("127.0.0.1", control_port, 2000ms); }
};

}  // namespace

TEST_CASE("TLS end to end: frames over both links, set/get, authentication still required",
          "[integration][tls]") {
  TlsRig rig;
  // The control server's TLS link to the image server carries frames.
  const auto end = std::chrono::steady_clock::now() + 10s;
  while (rig.control->link().latest() == nullptr && std::chrono::steady_clock::now() < end)
    std::this_thread::sleep_for(10ms);
  REQUIRE(rig.control->link().latest() != nullptr);

  client::Client c(rig.options("ops", rig.pki.ca_cert));
  auto st = rig.connect(c);
  INFO(st.message());
  REQUIRE_FALSE(st);

  auto q = std::make_shared<core::FrameQueue>(16, core::QueuePolicy::drop_oldest);
  REQUIRE_FALSE(c.subscribe(q));
  std::uint64_t last = 0;
  for (int i = 0; i < 5; ++i) {
    auto f = q->pop(5000ms);
    REQUIRE(f);
    CHECK((*f)->header.sequence > last);
    last = (*f)->header.sequence;
    CHECK((*f)->image.cols == 64);
    CHECK((*f)->image.rows == 64);
  }
  REQUIRE_FALSE(c.unsubscribe());

  auto set = c.set_param("dwell_ns", 400);
  INFO((set ? std::string() : set.error().message()));
  REQUIRE(set.ok());
  auto got = c.get_param("dwell_ns");
  REQUIRE(got.ok());
  CHECK(got->value().number() == Approx(400));

  // TLS proves the server to the client, not the client to the server: a key is still needed.
  client::Client anonymous(rig.options("", rig.pki.ca_cert));
  auto refused = rig.connect(anonymous);
  REQUIRE(refused);
  CHECK(is(refused, core::Errc::unauthenticated));
  CHECK_THAT(refused.message(), Catch::Contains("requires authentication"));

  // A server certificate listed in place of its CA is trusted as is (pinning).
  client::Client pinned(rig.options("ops", rig.pki.server_cert));
  auto pst = rig.connect(pinned);
  INFO(pst.message());
  CHECK_FALSE(pst);
  CHECK(pinned.status().ok());
}

TEST_CASE(
    "TLS refusals: plain TCP on a TLS port, an untrusted CA, a wrong name, TLS to a plain port",
    "[integration][tls]") {
  TlsRig rig;

  SECTION("a plain client is told the server accepts only TLS") {
    for (const auto port : {rig.control_port, rig.image_port}) {
      client::Client plain(rig.options("ops", {}));
      auto st = plain.connect("127.0.0.1", port, 2000ms);
      REQUIRE(st);
      CHECK(is(st, core::Errc::failed_precondition));
      CHECK_THAT(st.message(), Catch::Contains("accepts only TLS"));
    }
  }
  SECTION("a client trusting another CA refuses the server") {
    client::Client c(rig.options("ops", rig.pki.other_ca_cert));
    auto st = rig.connect(c);
    REQUIRE(st);
    CHECK(is(st, core::Errc::unauthenticated));
    CHECK_THAT(st.message(), Catch::Contains("server certificate not trusted") &&
                                 Catch::Contains("unable to get local issuer certificate"));
  }
  SECTION("a certificate for other names is refused") {
    auto o = rig.options("ops", rig.pki.ca_cert);
    o.tls_server_name = "sem-pc.example";
    client::Client c(o);
    auto st = rig.connect(c);
    REQUIRE(st);
    CHECK(is(st, core::Errc::unauthenticated));
    CHECK_THAT(st.message(),
               Catch::Contains("hostname mismatch") && Catch::Contains("sem-pc.example"));
  }
  SECTION("a TLS client on a plain port fails its handshake") {
    image_server::ImageServerOptions io;
    io.listen = {"127.0.0.1", 0};
    io.shutdown_deadline = 500ms;
    image_server::ImageServer plain_server(io, image_server::make_backend(io.backend));
    auto port = plain_server.start();
    REQUIRE(port.ok());
    client::Client c(rig.options("ops", rig.pki.ca_cert));
    auto st = c.connect("127.0.0.1", *port, 1000ms);
    REQUIRE(st);
    CHECK_THAT(st.message(), Catch::Contains("TLS"));
    plain_server.stop();
  }
  // Nothing above disturbed the servers: a correct client still gets in.
  client::Client good(rig.options("ops", rig.pki.ca_cert));
  auto st = rig.connect(good);
  INFO(st.message());
  REQUIRE_FALSE(st);
  CHECK(good.status().ok());
}

TEST_CASE("TLS configuration errors are refused at start-up with the file named",
          "[integration][tls]") {
  const fs::path dir = make_rig_dir("tls-config");
  const TestPki pki = write_test_pki(dir);
  auth::TlsFlags f{pki.server_cert.string(), pki.server_key.string(), "", ""};

  SECTION("a key file readable by others") {
    ::chmod(pki.server_key.c_str(), 0644);
    auto r = auth::load_daemon_tls("", f);
    REQUIRE_FALSE(r.ok());
    CHECK(is(r.error(), core::Errc::permission_denied));
    CHECK_THAT(r.error().message(),
               Catch::Contains("server.key is accessible by group or others") &&
                   Catch::Contains("chmod 600"));
#ifdef SEMSERVO_CONTROL_SERVER_BIN
    const std::string cmd = std::string(SEMSERVO_CONTROL_SERVER_BIN) +
                            " --listen 127.0.0.1:0 --dashboard off" + " --tls-cert " +
                            pki.server_cert.string() + " --tls-key " + pki.server_key.string() +
                            " 2>&1";
    const auto run = run_command(cmd);
    CHECK(run.exit_code == 2);
    CHECK_THAT(run.output, Catch::Contains("server.key is accessible by group or others"));
#endif
  }
  SECTION("a key that does not belong to the certificate") {
    f.key_file = pki.other_key.string();
    auto r = auth::load_daemon_tls("", f);
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("does not belong to the certificate"));
  }
  SECTION("a certificate without its key") {
    f.key_file.clear();
    auto r = auth::load_daemon_tls("", f);
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("--tls-key"));
  }
  SECTION("a CA file that does not exist") {
    auto r = auth::load_client_tls((dir / "missing.crt").string());
    REQUIRE_FALSE(r.ok());
    CHECK_THAT(r.error().message(), Catch::Contains("missing.crt"));
  }
  std::error_code ec;
  fs::remove_all(dir, ec);
}

}  // namespace semservo::test
