# tools/experiments
