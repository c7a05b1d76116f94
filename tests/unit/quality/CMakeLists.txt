# tests/unit/quality
