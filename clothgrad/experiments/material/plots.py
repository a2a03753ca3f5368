"""The experiment's PNG plots: loss curves, per-fabric error bars, observed vs estimated strips."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clothgrad import Simulator, load_scene
from clothgrad.experiments.material.estimators import EstimationSettings
from clothgrad.experiments.material.runs import INITIAL_GUESS, RunSpec, observe

STRIP_FRAMES = 5
"""Panels of the observed-vs-estimated strips (first and last evaluated frame included)."""

_ERROR_FLOOR = 1e-3
"""Lowest error drawn in the bar plots [%] (log scale; smaller errors show at this height)."""

_ERRORS = (
    ("density_error", "density"),
    ("stretching_linear_error", "linear stretching"),
    ("stretching_nonlinear_error", "non-linear stretching"),
    ("bending_error", "bending"),
    ("simulation_error", "simulation E(X)"),
)


def plot_material_experiment(result: dict[str, Any], folder: str | os.PathLike) -> list[Path]:
    """Writes ``loss_curves.png``, ``errors.png`` and ``strip_<method>_<fabric>.png`` (each
    iterative method's estimate against the observation) into ``folder``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [_loss_curves(result, folder / "loss_curves.png"), _error_bars(result, folder / "errors.png")]
    for method, per_fabric in result["results"].items():
        if method == "baseline":
            continue
        for fabric, run in per_fabric.items():
            if "error" not in run:
                paths.append(_strip(result, run, folder / f"strip_{method}_{fabric}.png"))
    return paths


def _loss_curves(result: dict[str, Any], path: Path) -> Path:
    import matplotlib.pyplot as plt

    methods = [m for m in result["results"] if m != "baseline"]
    figure, axes = plt.subplots(1, max(1, len(methods)), figsize=(6 * max(1, len(methods)), 4.2), squeeze=False)
    for ax, method in zip(axes[0], methods):
        for fabric, run in result["results"][method].items():
            if "error" in run:
                continue
            losses = [np.nan if entry["loss"] is None else entry["loss"] for entry in run["history"]]
            ax.semilogy(np.sqrt(losses), lw=1, label=fabric)
        ax.set_title(f"{method}: loss over the growing horizon")
        ax.set_xlabel("iteration")
        ax.set_ylabel("RMS vertex distance [m] (√loss)")
        ax.legend(fontsize=6)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _error_bars(result: dict[str, Any], path: Path) -> Path:
    import matplotlib.pyplot as plt

    methods = list(result["results"])
    fabrics = result["fabrics"]
    figure, axes = plt.subplots(len(_ERRORS), 1, figsize=(max(6, 1.1 * len(fabrics) + 2), 2.3 * len(_ERRORS)), sharex=True)
    width = 0.8 / len(methods)
    positions = np.arange(len(fabrics))
    for ax, (key, title) in zip(np.atleast_1d(axes), _ERRORS):
        for i, method in enumerate(methods):
            values = [result["results"][method][fabric][key] for fabric in fabrics]
            values = [np.nan if v is None else max(_ERROR_FLOOR, 100 * v) for v in values]
            ax.bar(positions + (i - (len(methods) - 1) / 2) * width, values, width, label=method)
        ax.set_yscale("log")
        ax.set_ylim(bottom=_ERROR_FLOOR)
        ax.set_ylabel(f"{title} [%]")
        ax.grid(axis="y", alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    np.atleast_1d(axes)[-1].set_xticks(positions, fabrics, rotation=30, ha="right", fontsize=7)
    figure.suptitle(f"per-fabric errors ({result['dialect']} dialect)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _strip(result: dict[str, Any], run: dict[str, Any], path: Path) -> Path:
    """Observed (top row) and estimated (bottom row) cloth at ``STRIP_FRAMES`` frames."""
    import matplotlib.pyplot as plt

    from clothgrad.viz import render_strip

    settings = EstimationSettings(**result["settings"])
    folder = None if run["observation"] == "simulated" else run["observation"]
    spec = RunSpec(run["fabric"], run["method"], result["dialect"], settings, folder)
    observation = observe(spec)
    sim = Simulator(load_scene("wind", material=INITIAL_GUESS, dialect=result["dialect"]))
    params = sim.params
    for name in ("density", "stretching", "bending"):
        setattr(params, name, torch.tensor(run["estimate"][name], dtype=sim.dtype))
    frames = settings.frames_eval
    with torch.no_grad():
        estimated = sim.rollout(frames * sim.scene.frame_steps, state=observation.start, params=params)[:: sim.scene.frame_steps]
    observed = observation.positions[: frames + 1]
    shown = np.unique(np.linspace(0, frames, STRIP_FRAMES).round().astype(int))
    rows = []
    for label, positions in (("observed", observed), ("estimated", estimated)):
        row_path = path.with_name(f"{path.stem}_{label}.png")
        render_strip(row_path, positions[shown], sim.faces, count=len(shown), title=f"{label}: {run['fabric']} ({run['method']}), frames {', '.join(map(str, shown))}")
        rows.append(plt.imread(row_path))
        row_path.unlink()
    width = min(row.shape[1] for row in rows)
    plt.imsave(path, np.concatenate([row[:, :width] for row in rows], axis=0))
    return path
