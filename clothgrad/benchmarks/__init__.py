"""Benchmarks run by ``clothgrad bench ...`` (importable, so tests can run tiny settings)."""

from clothgrad.benchmarks.physics import format_table, hanging_sheet, run_physics_benchmark

__all__ = ["format_table", "hanging_sheet", "run_physics_benchmark"]
