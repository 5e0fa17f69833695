"""Workflows on top: CLI, benchmarks, demo. May import every layer."""
