find_package(benchmark REQUIRED)
# One benchmark program per area; scripts/bench runs them all and writes docs/performance.md.
