#include "semservo/hw/serial_exchange.hpp"

#include <algorithm>

#include <fmt/format.h>

namespace semservo::hw {

using core::Errc;
using core::Error;

std::string printable(const std::string& reply) {
  std::string out;
  for (unsigned char c : reply) {
    if (c >= 0x20 && c < 0x7f)
      out += static_cast<char>(c);
    else
      out += fmt::format("\\x{:02x}", c);
  }
  return out;
}

core::Result<std::string> serial_query(SerialLine& line, const SerialExchange& ex,
                                       const std::string& command,
                                       const std::function<core::Status()>& send, int attempts) {
  attempts = std::max(1, attempts);
  for (int attempt = 1; attempt <= attempts; ++attempt) {
    line.discard_input();
    if (auto st = send(); st) return st;
    const auto deadline = std::chrono::steady_clock::now() + ex.reply_timeout;
    for (;;) {
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
          deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) break;
      auto got = line.read_until(ex.terminator, left);
      if (!got) {
        if (got.error().code == make_error_code(Errc::timeout)) break;
        return Error(Errc::unavailable, fmt::format("{}: no reply to '{}': {}", ex.device, command,
                                                    got.error().message()));
      }
      std::string reply = ex.clean != nullptr ? ex.clean(got.value()) : got.value();
      if (!reply.empty()) return reply;  // blank lines and bare prompts are not replies
    }
  }
  return Error(Errc::timeout,
               attempts > 1 ? fmt::format("{}: no reply to '{}' within {} ms ({} attempts)",
                                          ex.device, command, ex.reply_timeout.count(), attempts)
                            : fmt::format("{}: no reply to '{}' within {} ms", ex.device, command,
                                          ex.reply_timeout.count()));
}

}  // namespace semservo::hw
