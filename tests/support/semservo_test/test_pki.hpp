#pragma once
// Certificates made at test time with OpenSSL's API (no openssl command needed): a CA, a server
// certificate it signs for 127.0.0.1 and localhost, and an unrelated CA a client may wrongly trust.
#include <sys/stat.h>

#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#include <openssl/x509v3.h>

#include <filesystem>
#include <memory>
#include <stdexcept>
#include <string>

namespace semservo::test {

struct TestPki {
  std::filesystem::path ca_cert;      ///< the CA that signed server_cert
  std::filesystem::path server_cert;  ///< SAN IP:127.0.0.1, DNS:localhost
  std::filesystem::path server_key;   ///< mode 0600
  std::filesystem::path other_ca_cert;
  std::filesystem::path other_key;  ///< a key that does not belong to server_cert (mode 0600)
};

namespace pki_detail {

using Key = std::unique_ptr<EVP_PKEY, decltype(&EVP_PKEY_free)>;
using Cert = std::unique_ptr<X509, decltype(&X509_free)>;

inline void check(bool ok, const char* what) {
  if (!ok) throw std::runtime_error(std::string("test PKI: ") + what);
}

inline Key make_key() {
  Key k(EVP_EC_gen("P-256"), &EVP_PKEY_free);
  check(k != nullptr, "EC key generation");
  return k;
}

inline void add_ext(X509* x, X509V3_CTX* ctx, int nid, const char* value) {
  X509_EXTENSION* e = X509V3_EXT_conf_nid(nullptr, ctx, nid, value);
  check(e != nullptr, value);
  X509_add_ext(x, e, -1);
  X509_EXTENSION_free(e);
}

/// Self-signed when `issuer` is null.
inline Cert make_cert(EVP_PKEY* key, const char* cn, X509* issuer, EVP_PKEY* issuer_key, bool ca,
                      long serial) {
  Cert x(X509_new(), &X509_free);
  X509_set_version(x.get(), 2);
  ASN1_INTEGER_set(X509_get_serialNumber(x.get()), serial);
  X509_gmtime_adj(X509_getm_notBefore(x.get()), -3600);
  X509_gmtime_adj(X509_getm_notAfter(x.get()), 86400);
  X509_set_pubkey(x.get(), key);
  X509_NAME* name = X509_get_subject_name(x.get());
  X509_NAME_add_entry_by_txt(name, "CN", MBSTRING_ASC, reinterpret_cast<const unsigned char*>(cn),
                             -1, -1, 0);
  X509_set_issuer_name(x.get(), issuer ? X509_get_subject_name(issuer) : name);
  X509V3_CTX ctx;
  X509V3_set_ctx_nodb(&ctx);
  X509V3_set_ctx(&ctx, issuer ? issuer : x.get(), x.get(), nullptr, nullptr, 0);
  add_ext(x.get(), &ctx, NID_subject_key_identifier, "hash");
  if (ca) {
    add_ext(x.get(), &ctx, NID_basic_constraints, "critical,CA:TRUE");
    add_ext(x.get(), &ctx, NID_key_usage, "critical,keyCertSign,cRLSign");
  } else {
    add_ext(x.get(), &ctx, NID_basic_constraints, "CA:FALSE");
    add_ext(x.get(), &ctx, NID_subject_alt_name, "IP:127.0.0.1,DNS:localhost");
    add_ext(x.get(), &ctx, NID_ext_key_usage, "serverAuth");
  }
  check(X509_sign(x.get(), issuer_key ? issuer_key : key, EVP_sha256()) > 0, "signing");
  return x;
}

inline void write_cert(const std::filesystem::path& p, X509* x) {
  BIO* b = BIO_new_file(p.c_str(), "w");
  check(b != nullptr && PEM_write_bio_X509(b, x) == 1, "writing a certificate");
  BIO_free(b);
}

inline void write_key(const std::filesystem::path& p, EVP_PKEY* k) {
  BIO* b = BIO_new_file(p.c_str(), "w");
  check(b != nullptr && PEM_write_bio_PrivateKey(b, k, nullptr, nullptr, 0, nullptr, nullptr) == 1,
        "writing a key");
  BIO_free(b);
  ::chmod(p.c_str(), 0600);
}

}  // namespace pki_detail

/// Writes ca.crt, server.crt, server.key, other-ca.crt and other.key into `dir`.
inline TestPki write_test_pki(const std::filesystem::path& dir) {
  using namespace pki_detail;
  TestPki p{dir / "ca.crt", dir / "server.crt", dir / "server.key", dir / "other-ca.crt",
            dir / "other.key"};
  auto ca_key = make_key(), server_key = make_key(), other_key = make_key();
  auto ca = make_cert(ca_key.get(), "semservo test CA", nullptr, nullptr, true, 1);
  auto server = make_cert(server_key.get(), "localhost", ca.get(), ca_key.get(), false, 2);
  auto other = make_cert(other_key.get(), "another CA", nullptr, nullptr, true, 3);
  write_cert(p.ca_cert, ca.get());
  write_cert(p.server_cert, server.get());
  write_key(p.server_key, server_key.get());
  write_cert(p.other_ca_cert, other.get());
  write_key(p.other_key, other_key.get());
  return p;
}

}  // namespace semservo::test
