"""Collision benchmark: forward step time of the crumpled cloth in the pyramid, and its parts.

For each resolution the built-in ``pyramid`` scene (the paper's ablation scene, starting from
the crumpled state of the original work) runs ``steps`` steps; per step the simulator records the
time of the implicit physics step, of collision detection (broad + narrow phase, all passes of
the impact-zone loop) and of the zone QPs, and the impacts, zones and QP sizes.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import torch

from clothgrad import Simulator, load_scene
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, write_json

_TABLE_COLUMNS = (
    ("resolution", "res", "{}"),
    ("vertices", "V", "{}"),
    ("step_s_mean", "step [s]", "{:.3f}"),
    ("physics_share", "physics", "{:.0%}"),
    ("detection_share", "detection", "{:.0%}"),
    ("qp_share", "QP", "{:.0%}"),
    ("impacts_mean", "impacts", "{:.0f}"),
    ("zones_mean", "zones", "{:.1f}"),
    ("largest_qp", "largest QP (n, m)", "{}"),
)


def run_collision_benchmark(
    resolutions: Sequence[int] = (16, 32),
    *,
    steps: int = 3,
    json_path: str | os.PathLike | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Time forward steps with collisions in the pyramid scene.

    Returns:
        ``{"cases": [{resolution, vertices, step_s_mean, step_s_std, physics_s_mean,
        detection_s_mean, qp_s_mean, physics_share, detection_share, qp_share, impacts_mean,
        zones_mean, zone_iterations_mean, largest_qp}, ...], "steps", "machine", "versions",
        "command"}``; times in seconds per step.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    result = {
        "cases": [_time_resolution(r, steps) for r in resolutions],
        "steps": steps,
        "machine": machine_info(),
        "versions": library_versions(),
        "command": " ".join(sys.argv) if command is None else command,
    }
    if json_path is not None:
        write_json(json_path, result)
    return result


def _time_resolution(resolution: int, steps: int) -> dict[str, Any]:
    # the original 64 × 64 crumpled state has one self-intersection: simulate it anyway
    sim = Simulator(load_scene("pyramid", resolution=resolution), initial_intersections="warn")
    state = sim.initial_state()
    sim.rollout(0)  # resets the statistics
    durations = []
    with torch.no_grad():
        for _ in range(steps):
            clock = time.perf_counter()
            state = sim.step(state)
            durations.append(time.perf_counter() - clock)
    stats = sim.stats()
    mean = statistics.fmean
    step = mean(durations)
    sizes = [size for sizes in stats["qp_sizes"] for size in sizes]
    return {
        "resolution": resolution,
        "vertices": sim.num_vertices,
        "step_s_mean": step,
        "step_s_std": statistics.pstdev(durations),
        "physics_s_mean": mean(stats["physics_seconds"]),
        "detection_s_mean": mean(stats["detection_seconds"]),
        "qp_s_mean": mean(stats["qp_seconds"]),
        "physics_share": mean(stats["physics_seconds"]) / step,
        "detection_share": mean(stats["detection_seconds"]) / step,
        "qp_share": mean(stats["qp_seconds"]) / step,
        "impacts_mean": mean(stats["impacts"]),
        "zones_mean": mean(stats["zones"]),
        "zone_iterations_mean": mean(stats["zone_iterations"]),
        "largest_qp": list(max(sizes, key=lambda s: s[0] * s[1])) if sizes else None,
    }


def format_collision_table(result: dict[str, Any]) -> str:
    """The cases of a :func:`run_collision_benchmark` result as an aligned text table."""
    return format_columns(result["cases"], _TABLE_COLUMNS)
