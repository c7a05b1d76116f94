#include "semservo/hw/remcon_protocol.hpp"

#include <fmt/format.h>
#include <cctype>
#include <charconv>
#include <cmath>
#include <cstdlib>

namespace semservo::hw::remcon {

namespace {

std::string_view trim(std::string_view s) {
  auto blank = [](char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\n'; };
  while (!s.empty() && blank(s.front())) s.remove_prefix(1);
  while (!s.empty() && blank(s.back())) s.remove_suffix(1);
  return s;
}

bool printable_ascii(std::string_view s) {
  for (unsigned char c : s)
    if (c < 0x20 || c >= 0x7f) return false;
  return true;
}

}  // namespace

ReplyLine parse_line(std::string_view raw) {
  const std::string_view s = trim(raw);
  ReplyLine r;
  r.text = std::string(s);
  if (s.empty()) {
    r.kind = LineKind::empty;
  } else if (s == "@") {
    r.kind = LineKind::accepted;
  } else if (s == "#") {
    r.kind = LineKind::invalid;
  } else if (s.front() == '>' && printable_ascii(s)) {
    r.kind = LineKind::value;
    r.text = std::string(trim(s.substr(1)));
  } else if (s.front() == '*') {
    const std::string_view digits = trim(s.substr(1));
    int code = 0;
    auto [p, ec] = std::from_chars(digits.data(), digits.data() + digits.size(), code);
    if (!digits.empty() && ec == std::errc() && p == digits.data() + digits.size()) {
      r.kind = LineKind::error;
      r.code = code;
    }
  }
  return r;
}

std::string_view error_meaning(int code) {
  switch (code) {
    case 600:
      return "unknown command";
    case 601:
      return "wrong number of parameters";
    case 602:
      return "wrong parameter type";
    case 603:
      return "parameter out of range";
    case 604:
      return "command timeout";
    case 605:
      return "catastrophic error, reboot the SEM PC";
    case 611:
      return "unexpected external control abort";
    case 613:
      return "value unattainable";
    case 614:
      return "option not fitted";
    case 615:
      return "cannot change this parameter now";
    case 616:
      return "cannot execute the command now";
    case 617:
      return "command too long";
    default:
      return {};
  }
}

core::Errc error_errc(int code) {
  using core::Errc;
  switch (code) {
    case 600:
      return Errc::unimplemented;
    case 601:
    case 602:
    case 617:
      return Errc::invalid_argument;
    case 603:
    case 613:
      return Errc::out_of_range;
    case 604:
      return Errc::timeout;
    case 611:
      return Errc::cancelled;
    case 614:
      return Errc::unimplemented;
    case 615:
    case 616:
      return Errc::failed_precondition;
    default:
      return Errc::internal;  // 605 and codes outside the table
  }
}

std::string format_number(double v) { return fmt::format("{:.9g}", v); }

std::optional<std::vector<double>> parse_numbers(std::string_view text) {
  std::vector<double> out;
  std::string_view s = trim(text);
  while (!s.empty()) {
    const auto end = s.find_first_of(" \t");
    const std::string_view field = s.substr(0, end);
    double v = 0;
    auto [p, ec] = std::from_chars(field.data(), field.data() + field.size(), v);
    if (ec != std::errc() || p != field.data() + field.size() || !std::isfinite(v))
      return std::nullopt;
    out.push_back(v);
    s = end == std::string_view::npos ? std::string_view{} : trim(s.substr(end));
  }
  if (out.empty()) return std::nullopt;
  return out;
}

}  // namespace semservo::hw::remcon
