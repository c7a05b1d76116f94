#pragma once
/// A task parameter's value as text on a command line or in a query ("k=v"), typed as it looks.
/// Shared by the task runner (tasks::ParamValue is this type), the dashboard and the CLI.
#include <cstdint>
#include <string>
#include <string_view>
#include <variant>

namespace semservo::runs {

using ParamValue = std::variant<double, std::int64_t, bool, std::string>;

/// Reads "k=v" text as typed as it looks: true/false, integer, number, else text.
ParamValue guess_value(std::string_view text);

}  // namespace semservo::runs
