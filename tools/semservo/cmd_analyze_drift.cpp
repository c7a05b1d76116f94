#include "cli.hpp"

namespace semservo::cli {

void add_analyze_drift(CLI::App& /*analyze*/, Context& /*ctx*/) {}

}  // namespace semservo::cli
