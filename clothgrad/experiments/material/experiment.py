"""The material-estimation experiment (paper §4.2, Table 2): every (fabric, method) run, the
summary over fabrics, the table beside the paper's, JSON and plots."""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, write_json
from clothgrad.experiments.material.estimators import EstimationSettings
from clothgrad.experiments.material.runs import METHODS, PAPER_METHODS, RUN_METRICS, RunSpec, run_estimation
from clothgrad.experiments.sweep import run_tasks
from clothgrad.materials import FABRICS

PAPER_TABLE_2: dict[str, dict[str, list[float] | None]] = {
    "baseline": {"runtime_per_step_per_iter": None, "density_error": [0.68, 0.46],
                 "stretching_nonlinear_error": [0.74, 0.23], "stretching_linear_error": [1.60, 1.19],
                 "bending_error": [0.70, 0.42], "simulation_error": [0.12, 0.030]},
    "lbfgs_fd": {"runtime_per_step_per_iter": [2.89, 0.02], "density_error": [0.042, 0.056],
                 "stretching_nonlinear_error": [0.64, 0.34], "stretching_linear_error": [0.72, 0.90],
                 "bending_error": [0.70, 0.43], "simulation_error": [0.049, 0.033]},
    "ours": {"runtime_per_step_per_iter": [2.03, 0.06], "density_error": [0.018, 0.020],
             "stretching_nonlinear_error": [0.57, 0.29], "stretching_linear_error": [0.45, 0.41],
             "bending_error": [0.77, 0.36], "simulation_error": [0.016, 0.014]},
}
"""The paper's Table 2 (mean, std over the 10 fabrics; errors as fractions, runtime s/step/iter).
The paper's L-BFGS row is Wang et al.'s finite-difference L-BFGS."""

_TABLE_COLUMNS = (
    ("method", "method", "{}"),
    ("runtime_per_step_per_iter", "runtime [s/step/iter]", "{}"),
    ("density_error", "density [%]", "{}"),
    ("stretching_nonlinear_error", "non-ln stretching [%]", "{}"),
    ("stretching_linear_error", "ln stretching [%]", "{}"),
    ("bending_error", "bending [%]", "{}"),
    ("simulation_error", "simulation [%]", "{}"),
)


def run_material_experiment(
    fabrics: Sequence[str] = FABRICS,
    methods: Sequence[str] = PAPER_METHODS,
    *,
    dialect: str = "arcsim",
    settings: EstimationSettings = EstimationSettings(),
    observed_frames: str | os.PathLike | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    json_path: str | os.PathLike | None = None,
    plots: str | os.PathLike | None = None,
    command: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Estimate each fabric's material with each method and evaluate it.

    Args:
        fabrics: True fabrics (``clothgrad.materials.FABRICS`` names).
        methods: Of ``"ours"``, ``"lbfgs_fd"``, ``"baseline"`` (the paper's, default) and
            ``"ours_lbfgs"``, ``"ours_adam"`` (L-BFGS, Adam on the simulator's gradients).
        dialect: ``"arcsim"`` or ``"diffsim"`` (the simulator conventions of observation and
            estimation; the initial guess is the same physical material in both).
        settings: Loss, horizon schedule, budgets, optimizer settings.
        observed_frames: Read the observations from OBJ frames instead of simulating them: this
            folder for one fabric, else its subfolder per fabric (``DIR/<fabric>/``).
        workers: Run the (fabric, method) tasks on a local Ray instance of this many CPUs.
        ray_address: Run them on this Ray cluster.
        json_path: Where to write the JSON result.
        plots: Folder for the PNG plots.
        command: The command line to record (default: ``sys.argv``).
        progress: Progress bars.

    Returns:
        ``{"results": {method: {fabric: {metric: value, ...}}}, "summary": {method: {metric:
        [mean, std]}}, "paper": PAPER_TABLE_2, "dialect", "fabrics", "methods", "settings",
        "observed_frames", "command", "versions", "machine"}``; each result also carries the
        estimate, the truth, every iteration and the per-frame simulation error.
    """
    fabrics, methods = list(fabrics), list(methods)
    _check_choices("fabric", fabrics, FABRICS)
    _check_choices("method", methods, METHODS)
    if dialect not in ("arcsim", "diffsim"):
        raise ValueError(f"dialect must be 'arcsim' or 'diffsim', got {dialect!r}")
    folders = _observation_folders(fabrics, observed_frames)
    specs = [
        RunSpec(fabric, method, dialect, settings, folders[fabric])
        for fabric in fabrics for method in methods
    ]
    serial = workers is None and ray_address is None
    outcomes = run_tasks(
        _run_quietly if not serial or not progress else _run_with_progress, specs,
        workers=workers, address=ray_address, description="material estimation", progress=progress,
    )
    results: dict[str, dict[str, Any]] = {method: {} for method in methods}
    for spec, outcome in zip(specs, outcomes):
        results[spec.method][spec.fabric] = outcome
    result = {
        "results": results,
        "summary": summarize(results),
        "paper": PAPER_TABLE_2,
        "dialect": dialect,
        "fabrics": fabrics,
        "methods": methods,
        "settings": dataclasses.asdict(settings),
        "observed_frames": None if observed_frames is None else str(observed_frames),
        "workers": workers,
        "ray_address": ray_address,
        "command": " ".join(sys.argv) if command is None else command,
        "versions": library_versions(),
        "machine": machine_info(),
    }
    if json_path is not None:
        write_json(json_path, result)
    if plots is not None:
        from clothgrad.experiments.material.plots import plot_material_experiment

        result["plots"] = [str(p) for p in plot_material_experiment(result, plots)]
        if json_path is not None:
            write_json(json_path, result)
    return result


def summarize(results: dict[str, dict[str, dict[str, Any]]]) -> dict[str, dict[str, list[float] | None]]:
    """``{method: {metric: [mean, std] over fabrics (std: population, as the paper's ±), or None
    where it does not apply}}``; failed runs (``"error"``) are left out and counted in ``failed``."""
    summary = {}
    for method, per_fabric in results.items():
        summary[method] = {}
        for metric in RUN_METRICS:
            values = [r[metric] for r in per_fabric.values() if r.get(metric) is not None]
            summary[method][metric] = [statistics.fmean(values), statistics.pstdev(values)] if values else None
        summary[method]["failed"] = sorted(fabric for fabric, r in per_fabric.items() if "error" in r)
    return summary


def format_table(result: dict[str, Any]) -> str:
    """Table 2: ours (mean ± std over the fabrics, in %) beside the paper's, and a line per run."""
    def cell(pair, percent=True):
        if pair is None:
            return "-"
        scale = 100.0 if percent else 1.0
        return f"{pair[0] * scale:.3g} ± {pair[1] * scale:.2g}"

    def rows(summary, methods):
        return [
            {"method": method, **{key: cell(summary[method].get(key), key != "runtime_per_step_per_iter")
                                  for key, _, _ in _TABLE_COLUMNS[1:]}}
            for method in methods if method in summary
        ]

    order = [m for m in METHODS if m in result["summary"]]
    source = "simulated observations" if result["observed_frames"] is None else f"observed frames {result['observed_frames']}"
    lines = [
        f"clothgrad ({result['dialect']} dialect, {len(result['fabrics'])} fabric(s), {source}; this machine):",
        format_columns(rows(result["summary"], order), _TABLE_COLUMNS),
        "",
        "paper (Liang et al. 2019, Table 2):",
        format_columns(rows(result["paper"], ["baseline", "lbfgs_fd", "ours"]), _TABLE_COLUMNS),
        "",
        "per run: density / linear stretching / simulation error [%], iterations, rollouts, s/step/iter (wall, CPU), stop",
    ]
    for method in order:
        for fabric, r in result["results"][method].items():
            if "error" in r:
                lines.append(f"  {method:8s} {fabric:20s} failed: {r['error']}")
                continue
            runtime = "-" if r["runtime_per_step_per_iter"] is None else f"{r['runtime_per_step_per_iter']:.4f}"
            if r.get("cpu_per_step_per_iter") is not None:
                runtime += f" {r['cpu_per_step_per_iter']:.4f}"
            lines.append(
                f"  {method:8s} {fabric:20s} {100 * r['density_error']:7.3f} {100 * r['stretching_linear_error']:8.2f} "
                f"{100 * r['simulation_error']:7.3f}  {r['iterations']:4d} {r['rollouts']:6d}  {runtime}  {r['stop_reason']}"
            )
    return "\n".join(lines)


def _run_with_progress(spec: RunSpec) -> dict[str, Any]:
    """A run with a progress bar of its iterations (the baseline has none)."""
    from tqdm import tqdm

    if spec.method == "baseline":
        return run_estimation(spec)
    with tqdm(total=spec.settings.max_iterations, desc=f"{spec.method} {spec.fabric}", unit="iter", leave=False) as bar:
        def progress(entry: dict[str, Any]) -> None:
            bar.set_postfix(horizon=entry["horizon"], loss=f"{entry['loss']:.2e}", refresh=False)
            bar.update(1)

        return run_estimation(spec, progress)


def _run_quietly(spec: RunSpec) -> dict[str, Any]:
    return run_estimation(spec)


def _observation_folders(fabrics: list[str], observed_frames: str | os.PathLike | None) -> dict[str, str | None]:
    if observed_frames is None:
        return {fabric: None for fabric in fabrics}
    root = Path(observed_frames)
    if len(fabrics) == 1:
        return {fabrics[0]: str(root)}
    return {fabric: str(root / fabric) for fabric in fabrics}


def _check_choices(kind: str, values: list[str], allowed: Sequence[str]) -> None:
    if not values:
        raise ValueError(f"no {kind}s given")
    unknown = [v for v in values if v not in allowed]
    if unknown:
        raise ValueError(f"unknown {kind}(s) {', '.join(unknown)}; choose from {', '.join(allowed)}")
    if len(set(values)) != len(values):
        raise ValueError(f"{kind}s given twice: {', '.join(values)}")
