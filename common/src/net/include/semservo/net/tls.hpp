#pragma once
/// Optional TLS (TLS 1.2 or newer, OpenSSL through Boost.Asio SSL) for links that leave the host.
/// A server with a context accepts only TLS; a client with a context verifies the server's
/// certificate against its CA file and the name it connects to. Plain TCP stays the default.
#include <memory>
#include <string>

#include <boost/system/error_code.hpp>

#include "semservo/core/error.hpp"

namespace boost::asio::ssl {
class context;
}  // namespace boost::asio::ssl

namespace semservo::net {

/// Shared by every session of a server or every connection of a client.
using TlsContextPtr = std::shared_ptr<boost::asio::ssl::context>;

/// Server side: `cert_chain_file` (PEM, the server certificate first, then intermediates) and its
/// private key. Errors name the file and what OpenSSL refused (missing file, key not matching).
/// The key file's permissions are the caller's check (auth::load_daemon_tls refuses a key
/// readable by group or others).
core::Result<TlsContextPtr> make_server_tls_context(const std::string& cert_chain_file,
                                                    const std::string& key_file);

/// Client side: the certificates trusted to sign the server's (PEM). A server certificate itself
/// may be listed instead of its CA: it is then trusted as is (pinning).
core::Result<TlsContextPtr> make_client_tls_context(const std::string& ca_file);

/// Text for a TLS error code: OpenSSL's reason ("certificate verify failed", "wrong version
/// number") rather than a bare number.
std::string tls_error_text(const boost::system::error_code& ec);

}  // namespace semservo::net
