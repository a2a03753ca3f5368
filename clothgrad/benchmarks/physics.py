"""Physics benchmark: forward and forward + backward time per step of hanging cloth.

Cases: a hanging n × n sheet for each requested resolution (the ``wind`` scene's constants with
a regular grid in place of its mesh), and the built-in ``wind`` scene itself (289 vertices, the
material-estimation experiment; goal: step + backward <= 0.01 s on 2 CPU cores). Collision
detection and repulsion are disabled: this is the physics step alone.

Per case, in a fresh :class:`~clothgrad.Simulator`:

- ``setup_s``: building the simulator;
- ``first_call_s``: the first ``rollout(1)`` (in the first case of a process this includes
  loading or JIT-compiling the Warp kernels);
- ``forward_s_mean`` / ``forward_s_std``: ``steps`` single ``sim.step`` calls under
  ``torch.no_grad`` after two warm-up steps; of which (means, from ``sim.stats()``)
  ``analysis_s`` (symbolic analyses: 0 once the pattern is analysed), ``factorization_s``,
  ``solve_s`` and ``assembly_s`` (the rest of the implicit step: forces, blocks, assembly);
- ``forward_backward_s_per_step``: a ``rollout(steps)`` with ``params.density`` and
  ``params.stretching`` requiring grad, loss ``positions.square().mean()``, ``backward()``; the
  total time divided by ``steps``. Measured on the second such rollout, as in an optimization
  loop: each recorded step keeps its own Cholesky factor for the adjoint solve, and the first
  rollout makes (symbolically analyses) those factor objects, later ones reuse them;
  ``first_forward_backward_s_per_step`` is the same for the first rollout;
- ``backward_over_forward``: in the second run, the time of ``backward()`` over the time of the
  recording forward rollout; ``backward_s_per_step`` that backward time per step.

``threads`` runs everything with that many threads in torch and the BLAS libraries (the JSON's
``machine.threads`` lists what ran).
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from clothgrad import Scene, Simulator, load_scene
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, thread_limit, write_json
from clothgrad.mesh import grid_mesh
from clothgrad.scene import ClothSpec, HandleSpec

_WARM_UP_STEPS = 2
_TABLE_COLUMNS = (
    ("name", "case", "{}"),
    ("vertices", "V", "{}"),
    ("first_call_s", "first call [s]", "{:.3f}"),
    ("forward_s_mean", "forward [s/step]", "{:.4f}"),
    ("forward_s_std", "± std", "{:.4f}"),
    ("assembly_s", "assembly", "{:.4f}"),
    ("factorization_s", "factor", "{:.4f}"),
    ("solve_s", "solve", "{:.4f}"),
    ("forward_backward_s_per_step", "fwd+bwd [s/step]", "{:.4f}"),
    ("first_forward_backward_s_per_step", "1st fwd+bwd", "{:.4f}"),
    ("backward_s_per_step", "bwd", "{:.4f}"),
    ("backward_over_forward", "bwd/fwd", "{:.2f}"),
)


def run_physics_benchmark(
    resolutions: Sequence[int] = (16, 32, 64),
    *,
    steps: int = 10,
    dtype: torch.dtype = torch.float64,
    threads: int | None = None,
    json_path: str | os.PathLike | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Times forward and forward + backward steps of hanging cloth (see the module docstring).

    Args:
        resolutions: Cells per side n of the hanging n × n sheets ((n + 1)² vertices).
        steps: Steps timed per measurement (>= 1).
        dtype: ``torch.float64`` or ``torch.float32``.
        threads: Threads for torch and the BLAS libraries (``None``: as they are).
        json_path: Where to write the result as JSON (parent folders are created); ``None``
            writes nothing.
        command: The command line recorded in the result (default: ``sys.argv`` joined).

    Returns:
        ``{"cases": [{name, vertices, setup_s, first_call_s, forward_s_mean, forward_s_std,
        forward_backward_s_per_step, backward_over_forward}, ...], "steps", "dtype",
        "machine": {platform, processor, cpu_count, torch_threads, load_average_1min},
        "versions": {python, torch, warp, numpy, scipy}, "command"}``; times in seconds.

    Raises:
        ValueError: For ``steps < 1`` or a resolution below 1.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    scenes = [_without_contact(s) for s in [hanging_sheet(n) for n in resolutions] + [load_scene("wind")]]
    with thread_limit(threads):
        cases = [_time_case(scene, steps=steps, dtype=dtype) for scene in scenes]
        machine = machine_info()
    result = {
        "cases": cases,
        "steps": steps,
        "dtype": str(dtype).removeprefix("torch."),
        "machine": machine,
        "versions": library_versions(),
        "command": " ".join(sys.argv) if command is None else command,
    }
    if json_path is not None:
        write_json(json_path, result)
    return result


def _without_contact(scene: Scene) -> Scene:
    """The physics benchmark times the implicit step alone (``clothgrad bench collisions``
    times contact handling)."""
    return dataclasses.replace(scene, disable=scene.disable | {"collision", "proximity"})


def hanging_sheet(cells: int) -> Scene:
    """The ``wind`` scene with a regular ``cells`` × ``cells`` grid as the cloth.

    A 1 m × 1 m :func:`~clothgrad.mesh.grid_mesh` in the vertical x–z plane (x ∈ [−0.5, 0.5],
    y = 0, z ∈ [−0.5, 0.5] m), at rest, held by handles at its two top corners; material
    (gray-interlock × 2), wind (5, 0, 0) m/s, gravity, dt 0.02 s and the collision constants
    are the ``wind`` scene's.

    Raises:
        ValueError: For ``cells < 1``.
    """
    base = load_scene("wind")
    grid = grid_mesh(cells, cells, width=1.0, height=1.0)
    u, w = grid.vertices[:, 0], grid.vertices[:, 1]
    sheet = dataclasses.replace(
        grid,
        vertices=np.stack([u - 0.5, np.zeros_like(u), w - 0.5], axis=1),
        velocities=np.zeros_like(grid.vertices),
    )
    top_corners = np.array([cells * (cells + 1), (cells + 1) ** 2 - 1], dtype=np.int64)
    return dataclasses.replace(
        base,
        cloths=(ClothSpec(mesh=sheet, material=base.cloths[0].material),),
        handles=(HandleSpec(nodes=top_corners),),
        name=f"hanging{cells}x{cells}",
    )


def format_table(result: dict[str, Any]) -> str:
    """The cases of a :func:`run_physics_benchmark` result as an aligned text table."""
    return format_columns(result["cases"], _TABLE_COLUMNS)


def _time_case(scene: Scene, *, steps: int, dtype: torch.dtype) -> dict[str, Any]:
    """All timings of one scene in a fresh simulator."""
    start = time.perf_counter()
    sim = Simulator(scene, dtype=dtype)
    setup_s = time.perf_counter() - start
    with torch.no_grad():
        start = time.perf_counter()
        sim.rollout(1)
        first_call_s = time.perf_counter() - start
        forward = _forward_step_times(sim, steps)
        split = physics_split(sim.stats())
    (first_forward_s, first_backward_s), (forward_s, backward_s) = _forward_backward_times(sim, steps)
    return {
        "name": scene.name,
        "vertices": sim.num_vertices,
        "setup_s": setup_s,
        "first_call_s": first_call_s,
        "forward_s_mean": statistics.fmean(forward),
        "forward_s_std": statistics.stdev(forward) if len(forward) > 1 else 0.0,
        **split,
        "forward_backward_s_per_step": (forward_s + backward_s) / steps,
        "first_forward_backward_s_per_step": (first_forward_s + first_backward_s) / steps,
        "backward_s_per_step": backward_s / steps,
        "backward_over_forward": backward_s / forward_s,
    }


def physics_split(stats: dict[str, list]) -> dict[str, float]:
    """Mean seconds per step of the implicit step's parts, from ``Simulator.stats()``:
    ``analysis_s``, ``factorization_s``, ``solve_s`` and ``assembly_s`` (the rest of
    ``physics_seconds``: forces, blocks, contacts, assembly)."""
    mean = statistics.fmean
    parts = {
        "analysis_s": mean(stats["analysis_seconds"]),
        "factorization_s": mean(stats["factorization_seconds"]),
        "solve_s": mean(stats["solve_seconds"]),
    }
    return {"assembly_s": mean(stats["physics_seconds"]) - sum(parts.values()), **parts}


def _forward_step_times(sim: Simulator, steps: int) -> list[float]:
    """Seconds of each of ``steps`` single steps, after warm-up steps (call under no_grad);
    ``sim.stats()`` then holds the timed steps alone."""
    state = sim.initial_state()
    for _ in range(_WARM_UP_STEPS):
        state = sim.step(state)
    sim.rollout(0, state=state)  # resets the statistics
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        state = sim.step(state)
        times.append(time.perf_counter() - start)
    return times


def _forward_backward_times(sim: Simulator, steps: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Seconds of a recording ``rollout(steps)`` and of its ``backward()``, after a warm-up, for
    the first such rollout and for a second one (module docstring)."""
    _recorded_rollout_times(sim, 1)  # warms up the adjoint kernels
    return _recorded_rollout_times(sim, steps), _recorded_rollout_times(sim, steps)


def _recorded_rollout_times(sim: Simulator, steps: int) -> tuple[float, float]:
    """Seconds of ``rollout(steps)`` with density and stretching requiring grad, and of the
    ``backward()`` of the loss ``positions.square().mean()``."""
    params = sim.params
    params.density.requires_grad_(True)
    params.stretching.requires_grad_(True)
    start = time.perf_counter()
    loss = sim.rollout(steps, params=params).square().mean()
    middle = time.perf_counter()
    loss.backward()
    return middle - start, time.perf_counter() - middle
