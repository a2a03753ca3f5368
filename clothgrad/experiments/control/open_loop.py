"""Method "ours" of Table 3: open-loop corner forces optimized by gradient descent through the
simulator (through its contacts with the table, the obstacle and the basket)."""

from __future__ import annotations

import time

import torch
from tqdm import tqdm

from clothgrad.experiments.control.task import CORNER_NODES, BasketTask, MethodResult


def optimize_controls(
    task: BasketTask,
    *,
    budget: int = 50,
    learning_rate: float = 0.1,
    success_error: float = 0.1,
    initial_controls: torch.Tensor | None = None,
    progress: bool = True,
) -> MethodResult:
    """Optimize the piecewise-constant corner forces [K, 4, 3] N with Adam on ``task.loss``.

    One sample is one rollout with its backward pass. The loop stops when a rollout's error is
    at most ``success_error`` or after ``budget`` samples; the best rollout is reported.

    Args:
        task: The task (its settings fix K and the horizon).
        budget: Most samples (rollouts).
        learning_rate: Adam's step [N] (Adam's steps are about this size per entry).
        success_error: Stop once the metric is at most this.
        initial_controls: Start [K, 4, 3] N (default: zero forces, the cloth left on the table).
        progress: Show a progress bar.
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int, got {budget!r}")
    shape = (task.settings.interval_count, len(CORNER_NODES), 3)
    start = torch.zeros(shape, dtype=task.target.dtype) if initial_controls is None else initial_controls
    controls = start.detach().clone().requires_grad_(True)
    optimizer = torch.optim.Adam([controls], lr=learning_rate)
    clock = time.perf_counter()
    curve, losses = [], []
    best = None
    bar = tqdm(range(1, budget + 1), desc="ours (open loop)", unit="sample", disable=not progress)
    for sample in bar:
        optimizer.zero_grad()
        positions = task.rollout_open_loop(controls)
        loss = task.loss(positions)
        error = task.error(positions)
        curve.append([sample, error])
        losses.append(float(loss.detach()))
        if best is None or error < best[0]:
            best = (error, sample, positions.detach(), controls.detach().clone())
        bar.set_postfix(error=f"{error:.3f}", best=f"{best[0]:.3f}")
        if error <= success_error:
            break
        loss.backward()
        optimizer.step()
    bar.close()
    error, samples, positions, best_controls = best
    return MethodResult(
        error=error,
        samples=samples,
        env_steps=0,
        simulated_steps=len(curve) * task.settings.horizon_steps,
        wall_s=time.perf_counter() - clock,
        curve=curve,
        positions=positions,
        details={"losses": losses, "learning_rate": learning_rate, "controls": best_controls.tolist()},
    )
