// The TCP SerialLine against a local serial-to-TCP bridge (a relay between a TCP client and the
// fake SEM's pseudo-terminal, as ser2net would be), and the RemCon32 column through it.
#include <catch2/catch.hpp>

#include <fcntl.h>
#include <poll.h>
#include <termios.h>
#include <unistd.h>

#include <atomic>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/read.hpp>
#include <boost/asio/write.hpp>
#include <thread>

#include "semservo/hw/fake_remcon32.hpp"
#include "semservo/hw/remcon_column.hpp"
#include "semservo/hw/tcp_serial_line.hpp"

using namespace semservo;
using namespace std::chrono_literals;
namespace asio = boost::asio;
using asio::ip::tcp;

namespace {

/// Accepts one client at a time on 127.0.0.1:ephemeral and relays its bytes to and from a tty.
/// drop() closes the current client (the bridge's link hangs up); the next client is accepted.
class Bridge {
 public:
  explicit Bridge(std::string tty)
      : tty_(std::move(tty)), acceptor_(io_, tcp::endpoint(asio::ip::address_v4::loopback(), 0)) {
    port_ = acceptor_.local_endpoint().port();
    acceptor_.non_blocking(true);
    thread_ = std::thread([this] { run(); });
  }
  ~Bridge() {
    stop_ = true;
    thread_.join();
  }
  unsigned short port() const { return port_; }
  void drop() { drop_ = true; }
  int clients() const { return clients_; }

 private:
  void run() {
    const int tty = ::open(tty_.c_str(), O_RDWR | O_NOCTTY | O_NONBLOCK);
    termios tio{};
    ::tcgetattr(tty, &tio);
    ::cfmakeraw(&tio);
    ::tcsetattr(tty, TCSANOW, &tio);
    while (!stop_) {
      boost::system::error_code ec;
      tcp::socket client(io_);
      acceptor_.accept(client, ec);
      if (ec) {
        std::this_thread::sleep_for(10ms);
        continue;
      }
      ++clients_;
      relay(client.native_handle(), tty);
    }
    ::close(tty);
  }
  void relay(int sock, int tty) {
    char buf[512];
    while (!stop_ && !drop_) {
      pollfd fds[2] = {{sock, POLLIN, 0}, {tty, POLLIN, 0}};
      if (::poll(fds, 2, 20) <= 0) continue;
      if (fds[0].revents & (POLLIN | POLLHUP)) {
        const ssize_t n = ::read(sock, buf, sizeof buf);
        if (n <= 0) break;
        [[maybe_unused]] auto w = ::write(tty, buf, static_cast<std::size_t>(n));
      }
      if (fds[1].revents & POLLIN) {
        const ssize_t n = ::read(tty, buf, sizeof buf);
        if (n > 0) [[maybe_unused]]
          auto w = ::write(sock, buf, static_cast<std::size_t>(n));
      }
    }
    drop_ = false;
  }

  std::string tty_;
  asio::io_context io_;
  tcp::acceptor acceptor_;
  unsigned short port_ = 0;
  std::atomic<bool> stop_{false};
  std::atomic<bool> drop_{false};
  std::atomic<int> clients_{0};
  std::thread thread_;
};

}  // namespace

TEST_CASE("TCP serial line: lines, timeouts, discard and hang-up", "[unit][remcon][tcp]") {
  asio::io_context io;
  tcp::acceptor acceptor(io, tcp::endpoint(asio::ip::address_v4::loopback(), 0));
  const auto port = acceptor.local_endpoint().port();
  auto line = hw::make_tcp_serial_line("127.0.0.1", port);
  CHECK(line->path() == "tcp:127.0.0.1:" + std::to_string(port));
  CHECK_FALSE(line->is_open());
  tcp::socket peer(io);
  std::thread accept([&] { acceptor.accept(peer); });
  REQUIRE_FALSE(line->open());
  accept.join();
  REQUIRE(line->is_open());

  REQUIRE_FALSE(line->write("VER?\r\n", 500ms));
  std::string got(6, '\0');
  asio::read(peer, asio::buffer(got));
  CHECK(got == "VER?\r\n");

  asio::write(peer, asio::buffer(std::string("@\r\n>Sm")));
  auto l = line->read_until('\r', 500ms);
  REQUIRE(l);
  CHECK(l.value() == "@");
  auto partial = line->read_until('\r', 100ms);  // ">Sm" has no CR yet
  REQUIRE_FALSE(partial);
  CHECK(partial.error().code == make_error_code(core::Errc::timeout));
  asio::write(peer, asio::buffer(std::string("artSEM\r\n")));
  l = line->read_until('\r', 500ms);
  REQUIRE(l);
  CHECK(l.value() == "\n>SmartSEM");  // the partial line was kept

  asio::write(peer, asio::buffer(std::string("stale\r\n")));
  std::this_thread::sleep_for(50ms);
  line->discard_input();
  asio::write(peer, asio::buffer(std::string("fresh\r")));
  l = line->read_until('\r', 500ms);
  REQUIRE(l);
  CHECK(l.value() == "fresh");

  peer.close();
  auto hung = line->read_until('\r', 500ms);
  REQUIRE_FALSE(hung);
  CHECK(hung.error().code == make_error_code(core::Errc::unavailable));
  CHECK(hung.error().message().find("hung up") != std::string::npos);

  acceptor.close();
  line->close();
  auto refused = line->open();
  REQUIRE(refused);
  CHECK(refused.message().find("cannot connect to tcp:127.0.0.1:") != std::string::npos);
}

TEST_CASE("RemCon32 through a serial-to-TCP bridge, including the bridge dropping the link",
          "[unit][remcon][tcp][pty]") {
  auto plant = std::make_shared<hw::InMemoryColumnPlant>();
  hw::FakeRemcon32::Options fo;
  fo.reply_delay = 10ms;
  hw::FakeRemcon32 fake(plant, fo);
  REQUIRE_FALSE(fake.start());
  Bridge bridge(fake.device_path());
  hw::RemconOptions co;
  co.ack_timeout = 400ms;
  co.result_timeout = 1500ms;
  auto col = hw::make_remcon_column("remcon-tcp:127.0.0.1:" + std::to_string(bridge.port()), co);
  REQUIRE(col);
  auto st = col.value()->connect();
  INFO(st.message());
  REQUIRE_FALSE(st);
  REQUIRE_FALSE(col.value()->set("magnification", 4200.5));
  CHECK(plant->get("magnification").value() == Approx(4200.5));
  CHECK(col.value()->get("magnification").value() == Approx(4200.5));

  bridge.drop();
  std::this_thread::sleep_for(100ms);
  auto got = col.value()->get("wd_mm");  // hang-up -> reconnect -> handshake -> FOC?
  INFO(got.error().message());
  REQUIRE(got);
  CHECK(*got == Approx(10));
  CHECK(bridge.clients() == 2);
}
