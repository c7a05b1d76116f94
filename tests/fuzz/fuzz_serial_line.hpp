#pragma once
/// A SerialLine whose every read is decided by the fuzz input: a reply line (arbitrary bytes),
/// a timeout, or a hang-up; writes occasionally fail. Never sleeps, so a driver's deadlines are
/// exercised without slowing the fuzzer down.
#include <fuzzer/FuzzedDataProvider.h>

#include <string>

#include "semservo/hw/serial_line.hpp"

namespace semservo::fuzz {

class FuzzSerialLine final : public hw::SerialLine {
 public:
  explicit FuzzSerialLine(FuzzedDataProvider& fdp) : fdp_(fdp) {}
  std::string path() const override { return "fuzz"; }
  core::Status open() override {
    if (fdp_.ConsumeIntegralInRange<int>(0, 31) == 0)
      return {core::Errc::unavailable, "cannot open fuzz: no such device"};
    open_ = true;
    return {};
  }
  void close() override { open_ = false; }
  bool is_open() const override { return open_; }
  core::Status write(std::string_view bytes, std::chrono::milliseconds) override {
    written += bytes;
    last_write_ok = false;
    switch (fdp_.ConsumeIntegralInRange<int>(0, 63)) {
      case 0:
        return {core::Errc::timeout, "write to fuzz timed out"};
      case 1:
        return {core::Errc::unavailable, "write to fuzz failed: the line hung up"};
      default:
        last_write_ok = true;
        return {};
    }
  }
  core::Result<std::string> read_until(char delimiter, std::chrono::milliseconds timeout) override {
    ++reads;
    if (fdp_.remaining_bytes() == 0)
      return core::Error{core::Errc::timeout, "no complete line from fuzz"};
    switch (fdp_.ConsumeIntegralInRange<int>(0, 15)) {
      case 0:
        return core::Error{core::Errc::timeout, "no complete line from fuzz"};
      case 1:
        return core::Error{core::Errc::unavailable, "read from fuzz failed: the line hung up"};
      default: {
        // A line as a device (or line noise) would send it; the delimiter is stripped as a real
        // line strips it, and may also occur inside (a driver must cope with anything).
        std::string s = fdp_.ConsumeRandomLengthString(96);
        return s;
      }
    }
  }
  void discard_input() override {}

  std::string written;
  bool last_write_ok = false;  ///< whether the most recent write went out
  std::size_t reads = 0;

 private:
  FuzzedDataProvider& fdp_;
  bool open_ = false;
};

}  // namespace semservo::fuzz
