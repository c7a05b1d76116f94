#include "cli.hpp"

namespace semservo::cli {

void add_device_commands(CLI::App& /*app*/, Context& /*ctx*/) {}

}  // namespace semservo::cli
