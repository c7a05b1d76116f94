#include "semservo/io/rect.hpp"

#include <array>
#include <charconv>

#include <fmt/format.h>

namespace semservo::io {

namespace {

std::string_view trim_blanks(std::string_view s) {
  while (!s.empty() && (s.front() == ' ' || s.front() == '\t')) s.remove_prefix(1);
  while (!s.empty() && (s.back() == ' ' || s.back() == '\t')) s.remove_suffix(1);
  return s;
}

/// One whole integer, nothing before or after it but blanks.
bool parse_int(std::string_view s, int& out) {
  s = trim_blanks(s);
  if (!s.empty() && s.front() == '+') s.remove_prefix(1);
  const auto [end, ec] = std::from_chars(s.data(), s.data() + s.size(), out);
  return !s.empty() && ec == std::errc() && end == s.data() + s.size();
}

}  // namespace

core::Result<cv::Rect> parse_rect(std::string_view text, std::string_view what) {
  if (trim_blanks(text).empty()) return cv::Rect{};
  std::array<int, 4> v{};
  std::string_view rest = text;
  bool ok = true;
  for (std::size_t i = 0; i < v.size() && ok; ++i) {
    const auto comma = rest.find(',');
    const bool last = i + 1 == v.size();
    // The last number runs to the end; the others end at a comma.
    if (last == (comma != std::string_view::npos)) ok = false;
    if (ok) ok = parse_int(rest.substr(0, comma), v[i]);
    if (!last && ok) rest.remove_prefix(comma + 1);
  }
  if (!ok) {
    return core::Error(core::Errc::invalid_argument,
                       fmt::format("{} '{}' is not x,y,w,h in pixels", what, text));
  }
  if (v[0] < 0 || v[1] < 0 || v[2] <= 0 || v[3] <= 0) {
    return core::Error(
        core::Errc::invalid_argument,
        fmt::format("{} '{}' is not x,y,w,h with x, y >= 0 and w, h > 0", what, text));
  }
  return cv::Rect(v[0], v[1], v[2], v[3]);
}

}  // namespace semservo::io
