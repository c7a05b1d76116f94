#pragma once
/// The name of a task state as users read it in summaries, the CLI and reports: the generated
/// enum name without its prefix, in lower case ("succeeded"); "unknown" for an unset or
/// unlisted value.
#include <cctype>
#include <string>
#include <string_view>

#include "semservo/v1/task.pb.h"

namespace semservo::v1 {

inline std::string task_state_name(TaskState s) {
  constexpr std::string_view kPrefix = "TASK_STATE_";
  if (s == TASK_STATE_UNSPECIFIED || !TaskState_IsValid(s)) return "unknown";
  std::string name = TaskState_Name(s).substr(kPrefix.size());
  for (char& c : name) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return name;
}

}  // namespace semservo::v1
