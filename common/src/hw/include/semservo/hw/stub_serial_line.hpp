#pragma once
/// A scripted SerialLine for unit tests: records what the driver wrote and answers from a
/// responder. Public fields so a test sets it up in one line each.
#include <deque>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "semservo/hw/serial_line.hpp"

namespace semservo::hw {

class StubSerialLine final : public SerialLine {
 public:
  /// Splits written bytes into requests.
  char request_terminator = '\r';
  /// Appended to each reply the responder returns.
  std::string reply_terminator = "\r";
  /// Called with each complete request (without terminator); an empty optional means silence.
  std::function<std::optional<std::string>(const std::string&)> responder;
  /// Every complete request, in order.
  std::vector<std::string> requests;
  /// Bytes waiting to be read (a test may push raw garbage here).
  std::string pending;
  bool hung_up = false;  ///< every read/write fails as a hang-up
  bool open_ = false;
  std::string path_ = "stub";

  std::string path() const override { return path_; }
  core::Status open() override {
    if (hung_up) return {core::Errc::unavailable, "cannot open stub: hung up"};
    open_ = true;
    return {};
  }
  void close() override { open_ = false; }
  bool is_open() const override { return open_; }
  core::Status write(std::string_view bytes, std::chrono::milliseconds) override {
    if (hung_up) return {core::Errc::unavailable, "write to stub failed: the line hung up"};
    partial_.append(bytes);
    for (auto pos = partial_.find(request_terminator); pos != std::string::npos;
         pos = partial_.find(request_terminator)) {
      std::string req = partial_.substr(0, pos);
      partial_.erase(0, pos + 1);
      requests.push_back(req);
      if (responder)
        if (auto reply = responder(req)) pending += *reply + reply_terminator;
    }
    return {};
  }
  core::Result<std::string> read_until(char delimiter, std::chrono::milliseconds timeout) override {
    if (hung_up)
      return core::Error{core::Errc::unavailable, "read from stub failed: the line hung up"};
    auto pos = pending.find(delimiter);
    if (pos == std::string::npos)
      return core::Error{core::Errc::timeout, "no complete line from stub within " +
                                                  std::to_string(timeout.count()) + " ms"};
    std::string line = pending.substr(0, pos);
    pending.erase(0, pos + 1);
    return line;
  }
  void discard_input() override { pending.clear(); }

 private:
  std::string partial_;
};

}  // namespace semservo::hw
