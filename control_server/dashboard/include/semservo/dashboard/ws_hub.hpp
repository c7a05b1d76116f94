#pragma once
/// The browsers' WebSocket connections (/ws): each gets the live feed's text messages (queued,
/// bounded) and the newest frame (older ones are skipped, never queued), one write at a time.
#include <atomic>
#include <deque>
#include <memory>
#include <string>
#include <vector>

#include <boost/asio/awaitable.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/beast/core/tcp_stream.hpp>
#include <boost/beast/websocket/stream.hpp>

#include "semservo/dashboard/http_util.hpp"
#include "semservo/dashboard/live_feed.hpp"
#include "semservo/dashboard/login_store.hpp"

namespace semservo::dashboard {

/// Thread safety: everything but count() runs on the network thread.
class WsHub {
 public:
  WsHub(LoginStore& logins, LiveFeed& feed) : logins_(logins), feed_(feed) {}

  /// Serves an upgrade request until the browser goes: checks origin, path and login first
  /// (refusals are answered with a JSON error), then sends the hello, the run's history and
  /// the latest frame, then whatever the feed brings.
  boost::asio::awaitable<void> serve(boost::beast::tcp_stream& stream, const Request& req,
                                     const std::string& peer);
  /// Queues a text message for every browser; keep_all false drops the queued status snapshots
  /// it supersedes. Then closes the sessions whose login expired or was logged out.
  void broadcast_text(const TextPtr& msg, bool keep_all);
  /// Makes `frame` the next frame of every browser.
  void broadcast_frame(const FramePtr& frame);
  /// Closes every session (their coroutines then end).
  void close_all();
  /// Forgets the sessions (at shutdown, before the network context goes).
  void clear() { sessions_.clear(); }
  int count() const { return count_.load(); }

 private:
  struct Session;
  boost::asio::awaitable<bool> admit(boost::beast::tcp_stream& stream, const Request& req,
                                     const std::string& peer, Who& who);
  boost::asio::awaitable<void> writer(std::shared_ptr<Session> s);

  LoginStore& logins_;
  LiveFeed& feed_;
  std::vector<std::shared_ptr<Session>> sessions_;
  std::atomic<int> count_{0};
};

}  // namespace semservo::dashboard
