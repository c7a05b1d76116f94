#pragma once
/// Pseudo-terminal plumbing for the fake serial devices: the fake owns the master side and a
/// driver opens the slave path exactly as it would open /dev/ttyUSB0.
#include <atomic>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "semservo/core/error.hpp"

namespace semservo::hw {

/// A pseudo-terminal opened with posix_openpt/grantpt/unlockpt/ptsname, slave in raw mode.
/// Move-only; closes both ends on destruction.
class PtyPair {
 public:
  static core::Result<PtyPair> open();
  PtyPair() = default;
  PtyPair(PtyPair&& o) noexcept;
  PtyPair& operator=(PtyPair&& o) noexcept;
  PtyPair(const PtyPair&) = delete;
  PtyPair& operator=(const PtyPair&) = delete;
  ~PtyPair();

  int master_fd() const { return master_fd_; }
  const std::string& slave_path() const { return slave_path_; }
  /// Closes the master (and the keep-alive slave descriptor): the slave side sees a hang-up.
  void close();

 private:
  int master_fd_ = -1;
  int slave_keepalive_fd_ = -1;  ///< keeps the master readable while no driver has the slave open
  std::string slave_path_;
};

/// Base of the in-process fake serial devices: a thread reads the master side, splits requests
/// on a terminator and answers through handle_request(). Faults for tests: silence, garbage,
/// hang-up. Thread safety: public methods may be called from any thread.
class PtyFakeDevice {
 public:
  virtual ~PtyFakeDevice();
  PtyFakeDevice(const PtyFakeDevice&) = delete;
  PtyFakeDevice& operator=(const PtyFakeDevice&) = delete;

  /// Opens a pseudo-terminal and starts answering on it.
  core::Status start();
  /// Stops answering and closes the pseudo-terminal.
  void stop();
  /// The path a driver opens (e.g. /dev/pts/3); empty before start().
  std::string device_path() const;

  /// Reads requests but never answers.
  void set_silent(bool on) { silent_ = on; }
  /// Answers every request with bytes that are not a valid reply.
  void set_garbage(bool on) { garbage_ = on; }
  /// Closes the master side: the driver's line hangs up.
  void hang_up() { stop(); }
  /// Every request received so far, without terminators.
  std::vector<std::string> requests() const;

 protected:
  PtyFakeDevice(char request_terminator, std::string reply_terminator);
  /// Answers one request; nullopt for commands that have no reply. Called on the fake's thread
  /// with the device mutex held.
  virtual std::optional<std::string> handle_request(const std::string& request) = 0;
  /// Writes one reply line (plus the reply terminator) at once, from handle_request(), for
  /// devices that answer in several lines with pauses between them. Honours silence and garbage.
  void send_now(const std::string& line);
  /// Guards the derived device's state against concurrent inspection from tests.
  mutable std::mutex device_mu_;

 private:
  void run();
  void write_all(const std::string& bytes);

  char request_terminator_;
  std::string reply_terminator_;
  PtyPair pty_;
  std::thread thread_;
  int wake_fd_[2] = {-1, -1};
  std::atomic<bool> running_{false};
  std::atomic<bool> silent_{false};
  std::atomic<bool> garbage_{false};
  mutable std::mutex log_mu_;
  std::vector<std::string> requests_;
  std::string path_;
};

}  // namespace semservo::hw
