#include "cli.hpp"

namespace semservo::cli {

void add_task_commands(CLI::App& /*app*/, Context& /*ctx*/) {}

}  // namespace semservo::cli
