"""Fidelity: how far a simulated trajectory is from an observed one, frame by frame.

The scene is simulated from the observed frame 0 (its positions, and its velocities — zero when
the file has no ``nv`` lines, as the original simulator writes a cloth at rest) for as many frames
as were observed (``frame_steps`` steps per frame, no autograd). For every frame the simulation
error of the paper (eq. 23) is reported, ``E = mean_j ‖X_j − Y_j‖ / L`` with ``L`` the cloth size,
and its mean over the frames after frame 0 is ``E(X)``. The steps with impacts are listed, since
after an impact an exact match is no longer possible (the original solves its zone QPs only to
about 1e-6).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clothgrad import Simulator, State, load_scene
from clothgrad.benchmarks.environment import library_versions, machine_info, write_json
from clothgrad.experiments.observed import read_observed_frames, simulation_error


def run_fidelity(
    scene_path: str | os.PathLike,
    observed_frames: str | os.PathLike,
    *,
    dialect: str = "diffsim",
    scene_options: dict[str, Any] | None = None,
    frames: int | None = None,
    cloth_size: float | None = None,
    json_path: str | os.PathLike | None = None,
    plot_path: str | os.PathLike | None = None,
    command: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Simulate a scene from an observed frame 0 and compare every frame.

    Args:
        scene_path: A scene (built-in name or JSON file).
        observed_frames: Folder of ``0000_00.obj, 0001_00.obj, …`` in the scene's vertex order.
        dialect: The scene file's dialect (``"diffsim"``: the original simulator's conventions).
        scene_options: Further options of ``load_scene`` (e.g. a built-in scene's ``material``).
        frames: Frames to compare (default: all observed).
        cloth_size: ``L`` [m] (default: the larger side of the cloth's material-space bounding box,
            1 m for the paper's wind scene).
        json_path, plot_path: Where to write the JSON result and the PNG plot.
        command: The command line to record.
        progress: Show a progress bar.

    Returns:
        ``{"scene", "dialect", "observed_frames", "frames", "cloth_size", "frame_error" [F]
        (frame 0 first), "simulation_error" (mean over frames 1…F−1), "simulation_error_first_25",
        "first_frame": {"mean_distance", "max_distance"} [m], "impact_steps", "impact_frames",
        "first_impact_frame", "max_error_before_impact", "wall_s", "command", "versions",
        "machine"}``.
    """
    sim = Simulator(load_scene(scene_path, dialect=dialect, **(scene_options or {})))
    observed = read_observed_frames(observed_frames, vertex_count=sim.num_vertices, frames=frames, dtype=sim.dtype)
    size = cloth_size if cloth_size is not None else _material_size(sim)
    steps_per_frame = sim.scene.frame_steps
    state = State(x=observed.positions[0], v=observed.velocities[0], step=0)
    simulated = [state.x]
    start = time.perf_counter()
    step_count = (observed.frame_count - 1) * steps_per_frame
    with torch.no_grad():
        for k in _progress(range(step_count), progress, f"fidelity {Path(str(scene_path)).stem}"):
            state = sim.step(state)
            if (k + 1) % steps_per_frame == 0:
                simulated.append(state.x)
    wall_s = time.perf_counter() - start
    simulated = torch.stack(simulated)
    error = simulation_error(simulated, observed.positions, size)
    distance = (simulated[1] - observed.positions[1]).norm(dim=-1) if observed.frame_count > 1 else error[:0]
    impacts = sim.stats()["impacts"]
    impact_steps = [k for k, count in enumerate(impacts) if count]
    # frame f is the state after steps (f − 1)·s … f·s − 1
    impact_frames = sorted({k // steps_per_frame + 1 for k in impact_steps})
    first_impact = impact_frames[0] if impact_frames else None
    before = error[1:first_impact] if first_impact else error[1:]
    result = {
        "scene": str(scene_path),
        "dialect": dialect,
        "observed_frames": str(observed_frames),
        "frames": observed.frame_count,
        "cloth_size": size,
        "frame_error": error.tolist(),
        "simulation_error": float(error[1:].mean()) if observed.frame_count > 1 else 0.0,
        "simulation_error_first_25": float(error[1:26].mean()) if observed.frame_count > 1 else 0.0,
        "first_frame": {
            "mean_distance": float(distance.mean()) if distance.numel() else 0.0,
            "max_distance": float(distance.max()) if distance.numel() else 0.0,
        },
        "impact_steps": impact_steps,
        "impact_frames": impact_frames,
        "first_impact_frame": first_impact,
        "max_error_before_impact": float(before.max()) if before.numel() else 0.0,
        "wall_s": wall_s,
        "command": command,
        "versions": library_versions(),
        "machine": machine_info(),
    }
    if json_path is not None:
        write_json(json_path, result)
    if plot_path is not None:
        plot_fidelity(result, plot_path)
    return result


def format_report(result: dict[str, Any]) -> str:
    """The per-frame errors and the summary as text."""
    errors = result["frame_error"]
    lines = [f"{result['scene']} ({result['dialect']}) against {result['observed_frames']}: "
             f"{result['frames']} frames, L = {result['cloth_size']:g} m"]
    lines.append("frame  E (mean distance / L)")
    lines += [f"{f:5d}  {e:.3e}" + ("  impact" if f in result["impact_frames"] else "") for f, e in enumerate(errors)]
    first = result["first_frame"]
    lines.append(f"frame 1: mean distance {first['mean_distance']:.3e} m, max {first['max_distance']:.3e} m")
    lines.append(f"E(X) over frames 1-{result['frames'] - 1}: {100 * result['simulation_error']:.5f} %; "
                 f"over frames 1-25: {100 * result['simulation_error_first_25']:.5f} %")
    if result["first_impact_frame"] is None:
        lines.append(f"no impacts; largest frame error {result['max_error_before_impact']:.3e}")
    else:
        lines.append(f"first impact in frame {result['first_impact_frame']} (steps {result['impact_steps'][:8]}"
                     f"{'…' if len(result['impact_steps']) > 8 else ''}); largest frame error before it "
                     f"{result['max_error_before_impact']:.3e}")
    return "\n".join(lines)


def plot_fidelity(result: dict[str, Any], path: str | os.PathLike) -> None:
    """Frame error against frame (log scale), impact frames marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errors = np.asarray(result["frame_error"][1:])
    frames = np.arange(1, len(errors) + 1)
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.semilogy(frames, np.maximum(errors, 1e-12), "o-", ms=3, label="E per frame")
    for i, frame in enumerate(result["impact_frames"]):
        ax.axvline(frame, color="tab:red", alpha=0.3, lw=1, label="impact" if i == 0 else None)
    ax.set_xlabel("frame")
    ax.set_ylabel("mean vertex distance / L")
    ax.set_title(f"{Path(result['scene']).stem} ({result['dialect']}): E(X) = {100 * result['simulation_error']:.4f} %")
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _material_size(sim: Simulator) -> float:
    uv, _ = sim.model.mesh.material_coordinates()
    return float((uv.max(axis=0) - uv.min(axis=0)).max())


def _progress(iterable, enabled: bool, description: str):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=description, unit="step")
