#include "semservo/net/tls.hpp"

#include <openssl/err.h>
#include <openssl/ssl.h>
#include <openssl/x509.h>
#include <openssl/x509_vfy.h>

#include <fmt/format.h>
#include <boost/asio/ssl/context.hpp>
#include <boost/asio/ssl/error.hpp>

namespace semservo::net {
namespace ssl = boost::asio::ssl;
using core::Errc;
using core::Error;

namespace {

/// TLS 1.2 or newer, no renegotiation, no compression: the only options semservo offers.
ssl::context base_context(ssl::context::method m) {
  ssl::context ctx(m);
  ctx.set_options(ssl::context::default_workarounds | ssl::context::no_sslv2 |
                  ssl::context::no_sslv3 | ssl::context::no_tlsv1 | ssl::context::no_tlsv1_1 |
                  ssl::context::no_compression);
  SSL_CTX_set_min_proto_version(ctx.native_handle(), TLS1_2_VERSION);
  return ctx;
}

std::string openssl_reason(const boost::system::error_code& ec) {
  std::string m = ec.message();
  // Asio appends the library in parentheses ("no such file (system library)"); keep the reason.
  if (auto p = m.find(" ("); p != std::string::npos && !m.empty() && m.back() == ')') m.resize(p);
  return m;
}

}  // namespace

core::Result<TlsContextPtr> make_server_tls_context(const std::string& cert_chain_file,
                                                    const std::string& key_file) {
  if (cert_chain_file.empty() || key_file.empty())
    return Error{Errc::invalid_argument,
                 "TLS needs both a certificate file and a private key file"};
  auto ctx = std::make_shared<ssl::context>(base_context(ssl::context::tls_server));
  boost::system::error_code ec;
  ctx->use_certificate_chain_file(cert_chain_file, ec);
  if (ec)
    return Error{Errc::invalid_argument,
                 fmt::format("TLS certificate file {}: {}", cert_chain_file, openssl_reason(ec))};
  ctx->use_private_key_file(key_file, ssl::context::pem, ec);
  const auto packed = static_cast<unsigned long>(static_cast<unsigned int>(ec.value()));
  const bool mismatch = ec && ERR_GET_LIB(packed) == ERR_LIB_X509 &&
                        ERR_GET_REASON(packed) == X509_R_KEY_VALUES_MISMATCH;
  if (ec && !mismatch)
    return Error{Errc::invalid_argument,
                 fmt::format("TLS key file {}: {}", key_file, openssl_reason(ec))};
  if (ec || SSL_CTX_check_private_key(ctx->native_handle()) != 1) {
    ERR_clear_error();
    return Error{Errc::invalid_argument,
                 fmt::format("TLS key file {} does not belong to the certificate in {}", key_file,
                             cert_chain_file)};
  }
  return ctx;
}

core::Result<TlsContextPtr> make_client_tls_context(const std::string& ca_file) {
  if (ca_file.empty())
    return Error{Errc::invalid_argument, "TLS needs a CA file to verify the server"};
  auto ctx = std::make_shared<ssl::context>(base_context(ssl::context::tls_client));
  boost::system::error_code ec;
  ctx->load_verify_file(ca_file, ec);
  if (ec)
    return Error{Errc::invalid_argument,
                 fmt::format("TLS CA file {}: {}", ca_file, openssl_reason(ec))};
  // A listed server certificate is a trust anchor by itself (pinning without its CA).
  X509_STORE_set_flags(SSL_CTX_get_cert_store(ctx->native_handle()), X509_V_FLAG_PARTIAL_CHAIN);
  ctx->set_verify_mode(ssl::verify_peer | ssl::verify_fail_if_no_peer_cert);
  return ctx;
}

std::string tls_error_text(const boost::system::error_code& ec) { return openssl_reason(ec); }

}  // namespace semservo::net
