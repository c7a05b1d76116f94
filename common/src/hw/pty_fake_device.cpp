// Pseudo-terminal pairs and the thread that lets a fake device answer on one.
#include "semservo/hw/pty_fake_device.hpp"

#include <fcntl.h>
#include <poll.h>
#include <termios.h>
#include <unistd.h>

#include <fmt/format.h>
#include <cerrno>
#include <cstdlib>
#include <cstring>

namespace semservo::hw {

using core::Errc;
using core::Error;

core::Result<PtyPair> PtyPair::open() {
  PtyPair p;
  p.master_fd_ = ::posix_openpt(O_RDWR | O_NOCTTY);
  if (p.master_fd_ < 0)
    return Error{Errc::unavailable, fmt::format("posix_openpt failed: {}", std::strerror(errno))};
  if (::grantpt(p.master_fd_) != 0 || ::unlockpt(p.master_fd_) != 0)
    return Error{Errc::unavailable,
                 fmt::format("grantpt/unlockpt failed: {}", std::strerror(errno))};
  char name[128] = {};
  if (::ptsname_r(p.master_fd_, name, sizeof name) != 0)
    return Error{Errc::unavailable, fmt::format("ptsname failed: {}", std::strerror(errno))};
  p.slave_path_ = name;
  p.slave_keepalive_fd_ = ::open(name, O_RDWR | O_NOCTTY);
  if (p.slave_keepalive_fd_ < 0)
    return Error{Errc::unavailable, fmt::format("cannot open {}: {}", name, std::strerror(errno))};
  termios tio{};
  if (::tcgetattr(p.slave_keepalive_fd_, &tio) == 0) {
    ::cfmakeraw(&tio);  // no echo, no CR/NL translation: bytes pass as a serial line would
    ::tcsetattr(p.slave_keepalive_fd_, TCSANOW, &tio);
  }
  int flags = ::fcntl(p.master_fd_, F_GETFL);
  ::fcntl(p.master_fd_, F_SETFL, flags | O_NONBLOCK);
  return p;
}

PtyPair::PtyPair(PtyPair&& o) noexcept { *this = std::move(o); }

PtyPair& PtyPair::operator=(PtyPair&& o) noexcept {
  if (this != &o) {
    close();
    master_fd_ = std::exchange(o.master_fd_, -1);
    slave_keepalive_fd_ = std::exchange(o.slave_keepalive_fd_, -1);
    slave_path_ = std::move(o.slave_path_);
  }
  return *this;
}

PtyPair::~PtyPair() { close(); }

void PtyPair::close() {
  if (slave_keepalive_fd_ >= 0) ::close(slave_keepalive_fd_);
  if (master_fd_ >= 0) ::close(master_fd_);
  slave_keepalive_fd_ = master_fd_ = -1;
}

PtyFakeDevice::PtyFakeDevice(char request_terminator, std::string reply_terminator)
    : request_terminator_(request_terminator), reply_terminator_(std::move(reply_terminator)) {}

PtyFakeDevice::~PtyFakeDevice() {
  // Derived classes must call stop() in their destructor; this is the last line of defence.
  stop();
}

core::Status PtyFakeDevice::start() {
  if (running_) return {};
  auto pty = PtyPair::open();
  if (!pty) return pty.error();
  if (::pipe(wake_fd_) != 0)
    return {Errc::unavailable, fmt::format("pipe failed: {}", std::strerror(errno))};
  pty_ = std::move(pty.value());
  {
    std::lock_guard lock(log_mu_);
    path_ = pty_.slave_path();
  }
  running_ = true;
  thread_ = std::thread([this] { run(); });
  return {};
}

void PtyFakeDevice::stop() {
  if (thread_.joinable()) {
    running_ = false;
    char c = 1;
    [[maybe_unused]] auto n = ::write(wake_fd_[1], &c, 1);
    thread_.join();
  }
  running_ = false;
  pty_.close();
  for (int& fd : wake_fd_) {
    if (fd >= 0) ::close(fd);
    fd = -1;
  }
}

std::string PtyFakeDevice::device_path() const {
  std::lock_guard lock(log_mu_);
  return path_;
}

std::vector<std::string> PtyFakeDevice::requests() const {
  std::lock_guard lock(log_mu_);
  return requests_;
}

void PtyFakeDevice::write_all(const std::string& s) {
  const int fd = pty_.master_fd();
  std::size_t off = 0;
  while (off < s.size()) {
    ssize_t n = ::write(fd, s.data() + off, s.size() - off);
    if (n > 0) {
      off += static_cast<std::size_t>(n);
    } else if (n < 0 && (errno == EAGAIN || errno == EINTR)) {
      pollfd p{fd, POLLOUT, 0};
      ::poll(&p, 1, 20);
    } else {
      return;
    }
  }
}

void PtyFakeDevice::send_now(const std::string& line) {
  if (silent_) return;
  write_all((garbage_ ? std::string("#\x7f?@!garbled") : line) + reply_terminator_);
}

void PtyFakeDevice::run() {
  std::string partial;
  const int fd = pty_.master_fd();
  while (running_) {
    pollfd fds[2] = {{fd, POLLIN, 0}, {wake_fd_[0], POLLIN, 0}};
    int r = ::poll(fds, 2, 100);
    if (r < 0 && errno != EINTR) break;
    if (fds[1].revents & POLLIN) break;
    if (!(fds[0].revents & POLLIN)) continue;
    char buf[512];
    ssize_t n = ::read(fd, buf, sizeof buf);
    if (n <= 0) continue;
    partial.append(buf, static_cast<std::size_t>(n));
    for (auto pos = partial.find(request_terminator_); pos != std::string::npos;
         pos = partial.find(request_terminator_)) {
      std::string req = partial.substr(0, pos);
      partial.erase(0, pos + 1);
      // Like the NV 40/1 CLE, ignore control characters other than the terminator.
      std::erase_if(req, [](char c) { return static_cast<unsigned char>(c) < 0x20; });
      {
        std::lock_guard lock(log_mu_);
        requests_.push_back(req);
      }
      std::optional<std::string> reply;
      {
        std::lock_guard lock(device_mu_);
        reply = handle_request(req);
      }
      if (reply || garbage_) send_now(reply.value_or(std::string()));
    }
  }
}

}  // namespace semservo::hw
