"""Benchmarks run by ``clothgrad bench ...`` (importable, so tests can run tiny settings)."""

from clothgrad.benchmarks.collisions import format_collision_table, run_collision_benchmark
from clothgrad.benchmarks.physics import format_table, hanging_sheet, run_physics_benchmark

__all__ = ["format_collision_table", "format_table", "hanging_sheet", "run_collision_benchmark", "run_physics_benchmark"]
