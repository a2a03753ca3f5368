"""Collision benchmark: forward step time of the crumpled cloth in the pyramid, and its parts.

For each resolution the built-in ``pyramid`` scene (the paper's ablation scene, starting from
the crumpled state of the original work; ``dialect="arcsim"``, SI, or ``"diffsim"``, the
original's conventions) runs ``steps`` steps; per step the simulator records the time of the
implicit step (split into assembly, symbolic analysis, factorization and solve), of collision
detection (broad + narrow phase, all passes of the impact-zone loop) and of the zone QPs, and the
impacts, zones, QP sizes and solvers (dense or sparse), and every fallback (rigid or frozen zone).
With ``backward=True`` a second simulator runs the same steps recording for backward and times
the ``backward()`` of the loss ``mean |x|`` of the last positions.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch

from clothgrad import Simulator, State, load_scene
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, thread_limit, write_json
from clothgrad.benchmarks.physics import physics_split

_TABLE_COLUMNS = (
    ("resolution", "res", "{}"),
    ("dialect", "dialect", "{}"),
    ("vertices", "V", "{}"),
    ("step_s_mean", "step [s]", "{:.3f}"),
    ("step_s_max", "max [s]", "{:.3f}"),
    ("assembly_s", "assembly", "{:.3f}"),
    ("factorization_s", "factor", "{:.3f}"),
    ("detection_s_mean", "detection", "{:.3f}"),
    ("qp_s_mean", "QP", "{:.3f}"),
    ("impacts_mean", "impacts", "{:.0f}"),
    ("zones_mean", "zones", "{:.1f}"),
    ("sparse_qps", "sparse QPs", "{}"),
    ("largest_qp", "largest QP (n, m)", "{}"),
    ("fallback_steps", "fallbacks", "{}"),
    ("backward_s_per_step", "bwd [s/step]", "{}"),
)


def run_collision_benchmark(
    resolutions: Sequence[int] = (16, 32),
    *,
    steps: int = 3,
    dialect: str = "arcsim",
    backward: bool = False,
    threads: int | None = None,
    json_path: str | os.PathLike | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Time forward steps with collisions in the pyramid scene.

    Args:
        resolutions: Pyramid resolutions (8, 16, 32, 64).
        steps: Steps per resolution (>= 1).
        dialect: ``"arcsim"`` or ``"diffsim"``.
        backward: Also time a recorded rollout's backward.
        threads: Threads for torch and the BLAS libraries (``None``: as they are).
        json_path: Where to write the result as JSON (``None``: nowhere).
        command: The command line recorded in the result (default: ``sys.argv`` joined).

    Returns:
        ``{"cases": [{resolution, dialect, vertices, step_s_mean, step_s_std, step_s_max, step_s,
        physics_s_mean, assembly_s, analysis_s, factorization_s, solve_s, detection_s_mean,
        qp_s_mean, physics_share, detection_share, qp_share, impacts_mean, zones_mean, zone_iterations_mean, qp_count, sparse_qps,
        largest_qp, fallback_steps, fallbacks, linear_solvers, backward_s_per_step}, ...],
        "steps", "machine", "versions", "command"}``; times in seconds per step.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    with thread_limit(threads):
        cases = [_time_resolution(r, steps, dialect, backward) for r in resolutions]
        machine = machine_info()
    result = {
        "cases": cases,
        "steps": steps,
        "machine": machine,
        "versions": library_versions(),
        "command": " ".join(sys.argv) if command is None else command,
    }
    if json_path is not None:
        write_json(json_path, result)
    return result


def _simulator(resolution: int, dialect: str) -> Simulator:
    # the original 64 × 64 crumpled state has one self-intersection: simulate it anyway
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*not intersection-free")
        return Simulator(load_scene("pyramid", resolution=resolution, dialect=dialect), initial_intersections="warn")


def _time_resolution(resolution: int, steps: int, dialect: str, backward: bool) -> dict[str, Any]:
    sim = _simulator(resolution, dialect)
    state = sim.initial_state()
    sim.rollout(0)  # resets the statistics
    durations = []
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fallbacks are counted below, not printed per step
        for _ in range(steps):
            clock = time.perf_counter()
            state = sim.step(state)
            durations.append(time.perf_counter() - clock)
    stats = sim.stats()
    mean = statistics.fmean
    sizes = [size for sizes in stats["qp_sizes"] for size in sizes]
    solvers = [solver for step_solvers in stats["qp_solvers"] for solver in step_solvers]
    return {
        "resolution": resolution,
        "dialect": dialect,
        "vertices": sim.num_vertices,
        "step_s_mean": mean(durations),
        "step_s_std": statistics.pstdev(durations),
        "step_s_max": max(durations),
        "step_s": durations,
        "physics_s_mean": mean(stats["physics_seconds"]),
        **physics_split(stats),
        "detection_s_mean": mean(stats["detection_seconds"]),
        "qp_s_mean": mean(stats["qp_seconds"]),
        "physics_share": mean(stats["physics_seconds"]) / mean(durations),
        "detection_share": mean(stats["detection_seconds"]) / mean(durations),
        "qp_share": mean(stats["qp_seconds"]) / mean(durations),
        "impacts_mean": mean(stats["impacts"]),
        "zones_mean": mean(stats["zones"]),
        "zone_iterations_mean": mean(stats["zone_iterations"]),
        "qp_count": len(sizes),
        "sparse_qps": solvers.count("sparse"),
        "largest_qp": list(max(sizes, key=lambda s: s[0] * s[1])) if sizes else None,
        "fallback_steps": sum(1 for uses in stats["fallbacks"] if uses),
        "fallbacks": [uses for uses in stats["fallbacks"] if uses],
        "linear_solvers": sorted(set(stats["linear_solver"])),
        "backward_s_per_step": _backward_time(resolution, steps, dialect) if backward else None,
    }


def _backward_time(resolution: int, steps: int, dialect: str) -> float:
    """Seconds per step of the backward of ``mean |x|`` after a recorded rollout of ``steps``."""
    sim = _simulator(resolution, dialect)
    state = sim.initial_state()
    x0 = state.x.clone().requires_grad_(True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xs = sim.rollout(steps, state=State(x=x0, v=state.v))
    loss = xs[-1].abs().mean()
    clock = time.perf_counter()
    loss.backward()
    return (time.perf_counter() - clock) / steps


def format_collision_table(result: dict[str, Any]) -> str:
    """The cases of a :func:`run_collision_benchmark` result as an aligned text table."""
    cases = [
        {**case, "backward_s_per_step": "-" if case["backward_s_per_step"] is None else f"{case['backward_s_per_step']:.3f}"}
        for case in result["cases"]
    ]
    return format_columns(cases, _TABLE_COLUMNS)
