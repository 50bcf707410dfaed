"""Evaluation protocols: functions that return plain dicts (benchmarks call them, CLI modules print them)."""
