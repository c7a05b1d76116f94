#pragma once
/// Test rig: both daemons in-process on ephemeral loopback ports, plus a raw socket client for
/// feeding them malformed bytes.
#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>

#include "semservo/client/client.hpp"
#include "semservo/control_server/control_server.hpp"
#include "semservo/image_server/image_server.hpp"

namespace semservo::test {

struct RigOptions {
  std::string backend = "synthetic";  ///< the integration tests check synthetic-scan timing
  int width = 128, height = 128;
  double dwell_ns = 100;  ///< frame time = dwell x pixels (real time)
  int bit_depth = 8;
  std::size_t image_queue_depth = 4;
  std::size_t control_queue_depth = 4;
  std::chrono::milliseconds backoff_initial{20}, backoff_max{200};
  std::size_t control_send_buffer_bytes = 0;  ///< SO_SNDBUF of the control server's client sessions
};

/// Thread safety: drive from one test thread.
class LoopbackRig {
 public:
  explicit LoopbackRig(RigOptions o = {});
  ~LoopbackRig();

  /// Starts the image server (on its previous port after a stop, else ephemeral).
  void start_image_server();
  void stop_image_server();
  void start_control_server();
  void stop_control_server();

  std::uint16_t image_port() const { return image_port_; }
  std::uint16_t control_port() const { return control_port_; }
  image_server::ImageServer* image_server() { return image_.get(); }
  control_server::ControlServer* control_server() { return control_.get(); }

  /// A client connected to the control server (REQUIREs success).
  std::unique_ptr<client::Client> client(client::ClientOptions o = {});

  /// Polls `pred` every 10 ms until true or `timeout`; returns the final value.
  static bool eventually(const std::function<bool()>& pred,
                         std::chrono::milliseconds timeout = std::chrono::milliseconds(5000));

 private:
  RigOptions o_;
  std::unique_ptr<image_server::ImageServer> image_;
  std::unique_ptr<control_server::ControlServer> control_;
  std::uint16_t image_port_ = 0, control_port_ = 0;
};

/// A blocking TCP client that speaks raw bytes (for malformed-input tests).
class RawSocket {
 public:
  explicit RawSocket(std::uint16_t port);
  /// Connects to 127.0.0.1:`port` from `source_address` (another loopback address such as
  /// 127.0.0.2, or one of this machine's own non-loopback addresses: the traffic stays on lo).
  RawSocket(std::uint16_t port, const std::string& source_address);
  ~RawSocket();
  void write(const std::string& bytes);
  /// Sends an envelope with its length prefix.
  void send(const net::Envelope& env);
  /// Next envelope, or nullopt on close/timeout.
  std::optional<net::Envelope> receive(
      std::chrono::milliseconds timeout = std::chrono::milliseconds(3000));
  /// True when the peer has closed the connection (reads hit EOF) within `timeout`.
  bool closed_by_peer(std::chrono::milliseconds timeout = std::chrono::milliseconds(3000));
  /// Sends a valid Hello and returns the reply.
  std::optional<net::Envelope> hello();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// One of this machine's own IPv4 addresses that is not loopback (an interface that is up), or
/// nullopt when it has none. A socket bound to it and connected to 127.0.0.1 is a non-loopback
/// peer to the server, without any traffic leaving the machine.
std::optional<std::string> own_non_loopback_address();

}  // namespace semservo::test
