"""``clothgrad experiment control``: run the methods of Table 3, print the table beside the
paper's, and write the JSON, the plot of error against samples and the best rollout's video."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import torch

from clothgrad import SimulationError
from clothgrad.benchmarks.environment import format_columns, library_versions, machine_info, write_json
from clothgrad.experiments.control.fc_policy import train_fc_policy
from clothgrad.experiments.control.open_loop import optimize_controls
from clothgrad.experiments.control.point_mass import run_point_mass
from clothgrad.experiments.control.ppo import train_ppo
from clothgrad.experiments.control.task import BasketTask, MethodResult, TaskSettings

Method = Literal["ours", "ours_fc", "point_mass", "ppo"]
METHODS: tuple[Method, ...] = ("point_mass", "ppo", "ours", "ours_fc")
"""The methods in the paper's row order."""

PAPER_TABLE_3 = {
    "point_mass": {"error": 1.11, "samples": None},
    "ppo": {"error": 4.32, "samples": 10_000},
    "ours": {"error": 0.17, "samples": 53},
    "ours_fc": {"error": 0.39, "samples": 108},
}
"""The paper's Table 3: smallest distance to the target / cloth size, and samples used."""

METHOD_NAMES = {"point_mass": "Point mass", "ppo": "PPO", "ours": "Ours", "ours_fc": "Ours + FC"}

DEFAULT_BUDGETS = {"ours": 50, "ours_fc": 100, "ppo": 10_000}
"""Samples per method: rollouts for ours / ours + FC, environment steps for PPO."""

QUICK_SETTINGS = TaskSettings(
    horizon_steps=60, control_steps=30, interval_steps=10, policy_interval_steps=10, checkpoint_every=20
)
"""The ``--quick`` schedule: 0.6 s, forces during 0.3 s (a seconds-long smoke run)."""

QUICK_BUDGETS = {"ours": 2, "ours_fc": 2, "ppo": 20}

_COLUMNS = (
    ("method", "method", "{}"),
    ("error", "error", "{}"),
    ("samples", "samples", "{}"),
    ("env_steps", "env steps", "{}"),
    ("simulated_steps", "sim. steps", "{}"),
    ("wall_s", "wall [s]", "{}"),
    ("paper_error", "paper error", "{}"),
    ("paper_samples", "paper samples", "{}"),
)


def run_control(
    methods: Sequence[Method] = METHODS,
    *,
    settings: TaskSettings = TaskSettings(),
    budgets: dict[str, int] | None = None,
    seed: int = 0,
    success_error: float = 0.1,
    ppo_max_force: float = 1.0,
    json_path: str | os.PathLike | None = None,
    plot_path: str | os.PathLike | None = None,
    video_dir: str | os.PathLike | None = None,
    command: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the motion-control experiment and return (and optionally save) its results.

    Args:
        methods: Which methods to run (``"ours"``, ``"ours_fc"``, ``"point_mass"``, ``"ppo"``).
        settings: The task's schedule (default: the paper's, 7 s horizon, 3 × 1 s of control).
        budgets: Samples per method (default ``DEFAULT_BUDGETS``).
        seed: Seeds the FC policy's initialization and PPO.
        success_error: The gradient methods stop once their error is at most this.
        ppo_max_force: Force [N] of a unit PPO action.
        json_path: Where to write the JSON result.
        plot_path: Where to write the PNG plot (error against samples).
        video_dir: Where to write ``control_<method>.mp4`` of the best method's best rollout.
        command: The command line to record (default: ``sys.argv``).
        progress: Show progress bars.

    Returns:
        ``{"results": {method: {"error", "samples", "env_steps", "simulated_steps", "wall_s",
        "curve", "best_rollout", ...}}, "paper", "settings", "seed", "command", "versions",
        "machine"}`` (``best_rollout``: the best rollout's highest centre of mass, its closest
        approach and its end); a method whose simulation failed has ``{"failed": message}``.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {list(METHODS)}")
    budgets = {**DEFAULT_BUDGETS, **(budgets or {})}
    task = BasketTask(settings)
    outcomes: dict[str, MethodResult] = {}
    results: dict[str, Any] = {}
    for method in [m for m in METHODS if m in methods]:
        try:
            outcome = _run_method(method, task, settings, budgets, seed, success_error, ppo_max_force, progress)
        except SimulationError as error:
            results[method] = {"failed": str(error)}
            continue
        outcomes[method] = outcome
        results[method] = {**outcome.summary(), "best_rollout": _describe_rollout(task, outcome.positions)}
    result = {
        "results": results,
        "paper": PAPER_TABLE_3,
        "settings": {**settings.__dict__, "dt": task.sim.dt, "budgets": {m: budgets[m] for m in methods if m in budgets},
                     "success_error": success_error, "ppo_max_force": ppo_max_force},
        "seed": seed,
        "machine": machine_info(),
        "versions": {**library_versions(), **_rl_versions()},
        "command": " ".join(sys.argv) if command is None else command,
    }
    if outcomes and video_dir is not None:
        best = min(outcomes, key=lambda m: outcomes[m].error)
        result["video"] = str(_video(task, outcomes[best], Path(video_dir) / f"control_{best}.mp4", METHOD_NAMES[best]))
    if json_path is not None:
        write_json(json_path, result)
    if plot_path is not None and outcomes:
        _plot(outcomes, plot_path)
    return result


def format_table(result: dict[str, Any]) -> str:
    """Table 3: our errors and samples beside the paper's (errors in % of the cloth size)."""
    rows = []
    for method in METHODS:
        if method not in result["results"]:
            continue
        ours, paper = result["results"][method], PAPER_TABLE_3[method]
        row = {"method": METHOD_NAMES[method], "paper_error": f"{100 * paper['error']:.0f} %",
               "paper_samples": "-" if paper["samples"] is None else paper["samples"]}
        if "failed" in ours:
            row.update(error="failed", samples="-", env_steps="-", simulated_steps="-", wall_s="-")
        else:
            row.update(error=f"{100 * ours['error']:.1f} %", samples=ours["samples"], env_steps=ours["env_steps"],
                       simulated_steps=ours["simulated_steps"], wall_s=f"{ours['wall_s']:.0f}")
        rows.append(row)
    lines = [
        "Motion control (Table 3): smallest distance of the centre of mass to the basket bottom / 0.7 m;",
        "samples = rollouts (forward + backward) for ours, environment steps of 0.1 s for PPO.",
        format_columns(rows, _COLUMNS),
    ]
    for method, ours in result["results"].items():
        if "failed" in ours:
            lines.append(f"{METHOD_NAMES[method]}: {ours['failed']}")
    return "\n".join(lines)


def _run_method(method, task, settings, budgets, seed, success_error, ppo_max_force, progress) -> MethodResult:
    if method == "point_mass":
        return run_point_mass(task)
    if method == "ours":
        return optimize_controls(task, budget=budgets["ours"], success_error=success_error, progress=progress)
    if method == "ours_fc":
        return train_fc_policy(task, budget=budgets["ours_fc"], success_error=success_error, seed=seed, progress=progress)
    return train_ppo(settings, budget=budgets["ppo"], max_force=ppo_max_force, seed=seed, progress=progress)


def _describe_rollout(task: BasketTask, positions: torch.Tensor) -> dict[str, Any]:
    """Where the best rollout's centre of mass went: its highest point, its closest approach to
    the target and its end (a throw that lands by the end of the horizon and one that rests in
    the basket earlier have the same metric)."""
    com = task.centre_of_mass(positions.detach())
    distances = (com - task.target).norm(dim=-1)
    closest = int(distances.argmin())
    dt = task.sim.dt
    return {
        "highest_z_m": float(com[:, 2].max()), "highest_at_s": float(com[:, 2].argmax()) * dt,
        "closest_at_s": closest * dt, "final_com_m": com[-1].tolist(),
        "final_com_speed_m_per_s": float((com[-1] - com[-2]).norm()) / dt,
    }


def _rl_versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3

    return {"gymnasium": gymnasium.__version__, "stable_baselines3": stable_baselines3.__version__}


def _video(task: BasketTask, outcome: MethodResult, path: Path, title: str) -> Path:
    from clothgrad.viz import render_video

    sim = task.sim
    frame_steps = sim.scene.frame_steps
    positions = outcome.positions[::frame_steps]
    path.parent.mkdir(parents=True, exist_ok=True)
    obstacles = [(sim.obstacle_vertices(0), sim.obstacle_faces)]
    times = [k * frame_steps * sim.dt for k in range(positions.shape[0])]
    return render_video(path, positions, sim.faces, fps=1.0 / (frame_steps * sim.dt), obstacles=obstacles, times=times)


def _plot(outcomes: dict[str, MethodResult], path: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6.5, 4.5))
    for method, outcome in outcomes.items():
        samples = [max(s, 1) for s, _ in outcome.curve]
        errors = [100 * e for _, e in outcome.curve]
        label = f"{METHOD_NAMES[method]} ({100 * outcome.error:.0f} %)"
        if len(samples) == 1:
            axes.axhline(errors[0], linestyle="--", color="gray", label=label)
        else:
            axes.plot(samples, errors, marker="." if len(samples) < 200 else None, label=label)
    axes.axhline(50, color="black", linewidth=0.8, linestyle=":", label="in the basket (50 %)")
    axes.set_xscale("log")
    axes.set_yscale("log")
    axes.set_xlabel("samples (rollouts; PPO: environment steps)")
    axes.set_ylabel("smallest distance to target / cloth size [%]")
    axes.set_title("Motion control: drop the cloth into the basket")
    axes.legend(fontsize=8)
    figure.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
