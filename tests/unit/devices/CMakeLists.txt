# tests/unit/devices
