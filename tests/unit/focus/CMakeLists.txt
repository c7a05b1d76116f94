# tests/unit/focus
