#pragma once
/// Zeiss RemCon32 line protocol, pure parts (no I/O): reply lines, error codes, number format.
/// Every command gets an acknowledge line (`@` accepted, `#` invalid) and, after `@`, a result
/// line (`>` plus space-separated values, or `*` plus an error code).
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "semservo/core/error.hpp"

namespace semservo::hw::remcon {

enum class LineKind {
  empty,     ///< blank line (a lone LF of a CR LF pair, or a null-command echo)
  accepted,  ///< `@`
  invalid,   ///< `#`
  value,     ///< `>...`
  error,     ///< `*NNN`
  garbled,   ///< anything else
};

struct ReplyLine {
  LineKind kind = LineKind::garbled;
  std::string text;  ///< value text after `>`, or the whole cleaned line when garbled
  int code = 0;      ///< error code after `*`
};

/// Strips CR, LF and surrounding blanks, then classifies the line. `*` followed by anything but
/// a whole number is garbled.
ReplyLine parse_line(std::string_view raw);

/// The manual's meaning of an error code ("out of range"); empty for a code not in the table.
std::string_view error_meaning(int code);
/// The semservo error kind a code maps to (603 out_of_range, 604 timeout, 614 unimplemented...).
core::Errc error_errc(int code);

/// A number as the wire wants it: printf %g with 9 significant digits (never truncated to an
/// integer: RemCon32 takes MAG 5.5).
std::string format_number(double v);
/// Space-separated decimals (">65.60162 64.75846"); nullopt when any field is not a number.
std::optional<std::vector<double>> parse_numbers(std::string_view text);

}  // namespace semservo::hw::remcon
