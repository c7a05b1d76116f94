# tests/unit/registration
