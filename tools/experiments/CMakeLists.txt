# One program per experiment family; scripts/experiments runs them and writes docs/results/.
