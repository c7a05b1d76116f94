# tests/unit/tasks
