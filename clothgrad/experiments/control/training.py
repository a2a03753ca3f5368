"""The training loop that the two gradient methods of Table 3 share (open-loop forces, FC policy).

One sample is one rollout with its backward pass. The loop keeps the best rollout (smallest
error), stops once a rollout's error is at most ``success_error`` or after ``budget`` samples,
and ends early, reporting the best rollout before it, when the simulator stops a rollout
(``SimulationError``, e.g. a runaway); the failure is in ``details["simulation_failure"]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from tqdm import tqdm

from clothgrad.errors import SimulationError
from clothgrad.experiments.control.task import BasketTask, MethodResult

Rollout = Callable[[], tuple[torch.Tensor, torch.Tensor]]
"""Runs one sample's rollout: (positions [T + 1, V, 3] m, the controls that made it, detached)."""

Improve = Callable[[torch.Tensor], None]
"""Takes one optimization step from a rollout's loss [m²] (its graph still alive)."""


def train_through_simulator(
    task: BasketTask,
    *,
    name: str,
    budget: int,
    success_error: float,
    rollout: Rollout,
    improve: Improve,
    controls_key: str,
    env_steps_per_sample: int = 0,
    details: dict | None = None,
    progress: bool = True,
) -> MethodResult:
    """Run the loop (module docstring) and report its best rollout.

    Args:
        task: The task (loss, metric, horizon).
        name: The progress bar's label.
        budget: Most samples (rollouts), a positive int.
        success_error: Stop once the metric is at most this.
        rollout, improve: The method's rollout and step.
        controls_key: Name under which ``details`` keeps the best rollout's controls.
        env_steps_per_sample: Policy queries per rollout (0 for open-loop controls).
        details: The method's own entries of ``details`` (lists the steps fill in may be among
            them); ``"simulation_failure"``, ``"losses"`` and ``controls_key`` are added.
        progress: Show a progress bar.

    Raises:
        ValueError: For a budget that is not a positive int.
        SimulationError: When the very first rollout is stopped (there is nothing to report).
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int, got {budget!r}")
    clock = time.perf_counter()
    curve: list[list[float]] = []
    losses: list[float] = []
    best: tuple[float, int, torch.Tensor, torch.Tensor] | None = None
    simulation_failure = None
    bar = tqdm(range(1, budget + 1), desc=name, unit="sample", disable=not progress)
    for sample in bar:
        try:
            positions, controls = rollout()
        except SimulationError as failure:  # the training ran away: keep what it found
            if best is None:
                raise
            simulation_failure = f"sample {sample}: {failure}"
            break
        loss = task.loss(positions)
        error = task.error(positions)
        curve.append([sample, error])
        losses.append(float(loss.detach()))
        if best is None or error < best[0]:
            best = (error, sample, positions.detach(), controls)
        bar.set_postfix(loss=f"{losses[-1]:.3g}", error=f"{error:.3f}", best=f"{best[0]:.3f}")
        if error <= success_error:
            break
        improve(loss)
    bar.close()
    error, samples, positions, best_controls = best
    return MethodResult(
        error=error,
        samples=samples,
        env_steps=len(curve) * env_steps_per_sample,
        simulated_steps=len(curve) * task.settings.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=curve,
        positions=positions,
        details={"simulation_failure": simulation_failure, "losses": losses, **(details or {}),
                 controls_key: best_controls.tolist()},
    )


def check_positive(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value > 0`` (NaN included)."""
    if not (value > 0):
        raise ValueError(f"{name} must be positive, got {value}")
